"""LQR design, tracking controller, allocation and the paper's baseline.

Closed-loop tests use truth feedback on three plants: a small planar model of the paper
(eqs. 58-60 with a first-order servo), a small nonlinear 3-D rigid-body model written here
(independent of sitl.dynamics), and, when present, the project's plant (sitl.plant).
"""

import dataclasses
import math
import random

import numpy as np
import pytest

from firmware_py.control.allocation import (
    INVALID_INPUT,
    LOW_THRUST,
    SAT_PITCH,
    SAT_ROLL,
    SAT_THRUST,
    SAT_YAW,
    Allocator,
    describe_flags,
)
from firmware_py.control.baseline import PAPER_LQR_GAIN, PAPER_PITCH_PID, PaperBaselineController
from firmware_py.control.controller import Controller
from firmware_py.control.design import DesignError, channel_models, design, design_channel
from firmware_py.control.params import PARAMS, defaults
from firmware_py.estimation.state import EstimatorState
from firmware_py.interface.airframe import reference_airframe
from firmware_py.interface.conditions import apply_conditions
from firmware_py.interface.messages import ActuatorCommand
from firmware_py.navigation import Hover, TrajectoryPoint, paper_figure8
from firmware_py.params import ParamError, ParamStore

AIRFRAME = reference_airframe()
DT = 0.004  # control period (250 Hz)


# ---------------------------------------------------------------------------------------
# A small nonlinear 3-D model: rigid body about the CoG, thrust along the (tilted) body -z
# axis through the frame centre, quadratic body drag (still air), moving-mass torque -c x F
# with c = 2 mu (chi, upsilon, 0), rotor reaction torque, first-order rotors, first-order
# servos with slew and travel limits.
# ---------------------------------------------------------------------------------------
class SimplePlant:
    def __init__(self, airframe, position=(0.0, 0.0, 0.0), yaw=0.0, roll=0.0, pitch=0.0):
        self.m, self.g, self.mu = airframe.total_mass_kg, airframe.gravity_m_s2, airframe.mass_ratio
        self.J = airframe.hover_inertia_kg_m2()
        self.b = airframe.thrust_coeff_n_s2 * airframe.rotor_efficiency
        self.d = airframe.drag_torque_coeff_n_m_s2 * airframe.rotor_efficiency
        tilt = math.radians(airframe.rotor_tilt_deg)
        self.ts, self.tc = math.sin(tilt), math.cos(tilt)
        self.tau_r, self.tau_s = airframe.rotor_time_constant_s, airframe.servo_time_constant_s
        self.slew, self.travel = airframe.servo_slew_m_s, airframe.mass_travel_m
        self.om_lim = (airframe.rotor_speed_min_rad_s, airframe.rotor_speed_max_rad_s)
        self.drag = (airframe.drag_x_n_s2_m2, airframe.drag_y_n_s2_m2, airframe.drag_z_n_s2_m2)
        self.p, self.v = list(position), [0.0, 0.0, 0.0]
        cr, sr, cp, sp = math.cos(roll / 2), math.sin(roll / 2), math.cos(pitch / 2), math.sin(pitch / 2)
        cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
        self.q = [cy * cp * cr + sy * sp * sr, cy * cp * sr - sy * sp * cr,  # ZYX Euler angles
                  cy * sp * cr + sy * cp * sr, sy * cp * cr - cy * sp * sr]
        self.w = [0.0, 0.0, 0.0]
        om = airframe.hover_rotor_speed_rad_s
        self.om, self.mass, self.t = [om, om], [0.0, 0.0], 0.0

    def _f(self, v, q, w):
        qw, qx, qy, qz = q
        r00, r01, r02 = 1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)
        r10, r11, r12 = 2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)
        r20, r21, r22 = 2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)
        u = (r00 * v[0] + r10 * v[1] + r20 * v[2], r01 * v[0] + r11 * v[1] + r21 * v[2],
             r02 * v[0] + r12 * v[1] + r22 * v[2])
        thrust = self.b * (self.om[0] ** 2 + self.om[1] ** 2)
        fx, fy, fz = (-dc * uc * abs(uc) for dc, uc in zip(self.drag, u))
        fy, fz = fy + thrust * self.ts, fz - thrust * self.tc
        cx, cy = 2 * self.mu * self.mass[0], 2 * self.mu * self.mass[1]
        tau = (-cy * fz, cx * fz, -cx * fy + cy * fx + self.d * (self.om[1] ** 2 - self.om[0] ** 2))
        acc = ((r00 * fx + r01 * fy + r02 * fz) / self.m, (r10 * fx + r11 * fy + r12 * fz) / self.m,
               (r20 * fx + r21 * fy + r22 * fz) / self.m + self.g)
        jx, jy, jz = self.J
        wx, wy, wz = w
        wd = ((tau[0] - (jz - jy) * wy * wz) / jx, (tau[1] - (jx - jz) * wz * wx) / jy,
              (tau[2] - (jy - jx) * wx * wy) / jz)
        qd = (-0.5 * (qx * wx + qy * wy + qz * wz), 0.5 * (qw * wx + qy * wz - qz * wy),
              0.5 * (qw * wy + qz * wx - qx * wz), 0.5 * (qw * wz + qx * wy - qy * wx))
        return v, acc, qd, wd

    def step(self, cmd: ActuatorCommand, dt: float, substeps: int = 4) -> None:
        h = dt / substeps
        for _ in range(substeps):
            for i in range(2):
                u = min(max(cmd.rotor_speed_rad_s[i], self.om_lim[0]), self.om_lim[1])
                self.om[i] += (u - self.om[i]) * (1.0 - math.exp(-h / self.tau_r))
                u = min(max(cmd.mass_position_m[i], -self.travel), self.travel)
                self.mass[i] += max(min((u - self.mass[i]) / self.tau_s, self.slew), -self.slew) * h
            y = (self.p, self.v, self.q, self.w)

            def add(y, k, s):
                return tuple([a + s * b for a, b in zip(yy, kk)] for yy, kk in zip(y, k))

            k1 = self._f(*y[1:])
            k2 = self._f(*add(y, k1, h / 2)[1:])
            k3 = self._f(*add(y, k2, h / 2)[1:])
            k4 = self._f(*add(y, k3, h)[1:])
            self.p, self.v, self.q, self.w = (
                [a + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4) for a, b1, b2, b3, b4 in zip(*z)]
                for z in zip(y, k1, k2, k3, k4))
            norm = math.sqrt(sum(c * c for c in self.q))
            self.q = [c / norm for c in self.q]
            self.t += h

    def estimate(self) -> EstimatorState:
        qw, qx, qy, qz = self.q
        euler = (math.atan2(2 * (qw * qx + qy * qz), 1 - 2 * (qx * qx + qy * qy)),
                 math.asin(max(-1.0, min(1.0, 2 * (qw * qy - qz * qx)))),
                 math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz)))
        return EstimatorState(int(self.t * 1e6), tuple(self.p), tuple(self.v), tuple(self.q), euler,
                              tuple(self.w), tuple(self.mass), tuple(self.om))


def _truth_estimate(truth) -> EstimatorState:
    return EstimatorState(int(truth.time_s * 1e6), truth.position_ned_m, truth.velocity_ned_m_s,
                          truth.quaternion_wxyz, truth.euler_rad, truth.angular_velocity_frd_rad_s,
                          truth.mass_position_m, truth.rotor_speed_rad_s)


def _fly_simple(controller, reference, plant_airframe, duration_s, start=None, roll=0.0, pitch=0.0):
    """Fly with truth feedback; return times, position errors and the largest tilt."""
    plant = SimplePlant(plant_airframe, reference.sample(0.0).position if start is None else start, roll=roll,
                        pitch=pitch)
    times, errors, tilt = [], [], 0.0
    for k in range(int(round(duration_s / DT))):
        t = k * DT
        est = plant.estimate()
        cmd = controller.update(est, reference.sample(t), DT)
        plant.step(cmd, DT)
        times.append(t + DT)
        errors.append(math.dist(plant.p, reference.sample(t + DT).position))
        tilt = max(tilt, abs(est.euler_rad[0]), abs(est.euler_rad[1]))
    return np.array(times), np.array(errors), tilt


def _rms_max(times, errors, t0):
    sel = errors[times >= t0]
    return float(np.sqrt(np.mean(sel ** 2))), float(sel.max())


# ---------------------------------------------------------------------------------------
# Design
# ---------------------------------------------------------------------------------------
def test_design_report_ranks_poles_and_gains():
    report = design(AIRFRAME, defaults())
    assert set(report.channels) == {"roll", "pitch", "thrust", "yaw"}
    for ch in report.channels.values():
        assert ch.ctrb_rank == ch.n_states == len(ch.states) == len(ch.gain)
        assert ch.obsv_rank == ch.n_states
        assert all(p.real < 0.0 for p in ch.poles)
        assert all(math.isfinite(k) and isinstance(k, float) for k in ch.gain)
        # The closed-loop poles are those of A - B K.
        a, b, k = np.array(ch.A), np.array(ch.B), np.array([ch.gain])
        eig = np.sort_complex(np.linalg.eigvals(a - b @ k))
        assert np.allclose(eig, np.sort_complex(np.array(ch.poles)), atol=1e-6)
    # Lateral and longitudinal channels mirror each other (v' = +g roll, v' = -g pitch).
    roll, pitch = report.gains["roll"], report.gains["pitch"]
    assert roll[2:5] == pytest.approx(pitch[2:5])
    assert roll[0] == pytest.approx(-pitch[0]) and roll[5] == pytest.approx(-pitch[5])
    text = report.summary()
    assert "roll" in text and "ctrb rank 6/6" in text


def test_gains_equal_python_controls_lqr_to_the_bit():
    """The design's LQR is python-control's arithmetic without importing it (and matplotlib) in the autopilot."""
    import control

    report = design(AIRFRAME, defaults())
    for ch in report.channels.values():
        k, _, poles = control.lqr(np.array(ch.A), np.array(ch.B), np.array(ch.Q), np.array(ch.R))
        assert tuple(np.asarray(k)[0].tolist()) == ch.gain
        assert sorted((complex(p) for p in poles.tolist()), key=lambda p: (p.real, p.imag)) == list(ch.poles)
        assert ch.ctrb_rank == np.linalg.matrix_rank(control.ctrb(np.array(ch.A), np.array(ch.B)))
        assert ch.obsv_rank == np.linalg.matrix_rank(control.obsv(np.array(ch.A), np.array(ch.C)))


def test_design_recomputes_on_weight_and_airframe_changes():
    store = ParamStore(PARAMS)
    ctrl = Controller(AIRFRAME, store)
    before = ctrl.design_report().gains["roll"]
    store.set("LQR_Q_POS_XY", 4.0 * store["LQR_Q_POS_XY"])
    after = ctrl.design_report().gains["roll"]
    assert abs(after[0]) > abs(before[0])
    heavy = dataclasses.replace(AIRFRAME, body_inertia_xx_kg_m2=0.3)
    ctrl.set_airframe(heavy)
    assert ctrl.design_report().gains["roll"] != after


@pytest.mark.parametrize("r", [0.0, -1.0, math.nan])
def test_singular_input_weight_is_refused(r):
    weights = defaults()
    weights["LQR_R_TRQ_XY"] = r
    with pytest.raises(DesignError, match="positive definite|NaN"):
        design(AIRFRAME, weights)


def test_uncontrollable_and_undetectable_designs_are_refused():
    weightless = dataclasses.replace(AIRFRAME, gravity_m_s2=0.0)  # no tilt -> no horizontal force
    with pytest.raises(DesignError, match="not controllable"):
        design(weightless, defaults())
    model = channel_models(AIRFRAME)["roll"]
    with pytest.raises(DesignError, match="controllable"):
        design_channel(dataclasses.replace(model, B=np.zeros_like(model.B)), [1.0] * 6, 1.0)
    with pytest.raises(DesignError, match="semi-definite"):
        design_channel(model, [1.0, 1.0, -5.0, 1.0, 0.0, 1.0], 1.0)
    weights = defaults()
    weights["LQR_Q_INT_Z"] = 0.0  # an integral nobody weighs cannot be stabilised by LQR
    with pytest.raises(DesignError):
        design(AIRFRAME, weights)


def test_refused_weight_change_rolls_back():
    store = ParamStore(PARAMS)
    ctrl = Controller(AIRFRAME, store)
    gains = ctrl.design_report().gains
    with pytest.raises(DesignError):
        store.set("LQR_Q_INT_XY", 0.0)
    assert store["LQR_Q_INT_XY"] == defaults()["LQR_Q_INT_XY"]
    assert ctrl.design_report().gains == gains
    with pytest.raises(ParamError):
        store.set("LQR_R_THR", 0.0)  # below the declared range


def test_parameter_declarations():
    names = [p.name for p in PARAMS]
    assert len(names) == len(set(names))
    assert all(len(n) <= 16 for n in names)
    assert all(p.description and p.group for p in PARAMS)


# ---------------------------------------------------------------------------------------
# Allocation
# ---------------------------------------------------------------------------------------
def test_allocation_inverts_the_actuator_model():
    alloc = Allocator(AIRFRAME)
    b, d, mu = AIRFRAME.thrust_coeff_n_s2, AIRFRAME.drag_torque_coeff_n_m_s2, AIRFRAME.mass_ratio
    thrust, tx, ty, tz = 21.0, 0.05, -0.03, 0.02
    o1, o2, chi, ups, flags = alloc.allocate(thrust, tx, ty, tz, thrust)
    assert flags == 0 and describe_flags(flags) == "OK"
    assert b * (o1 ** 2 + o2 ** 2) == pytest.approx(thrust)
    assert d * (o2 ** 2 - o1 ** 2) == pytest.approx(tz)
    assert 2 * mu * thrust * ups == pytest.approx(tx)
    assert -2 * mu * thrust * chi == pytest.approx(ty)
    # The same torque needs twice the displacement at half the (measured) thrust.
    _, _, chi2, ups2, _ = alloc.allocate(thrust, tx, ty, tz, thrust / 2)
    assert ups2 == pytest.approx(2 * ups) and chi2 == pytest.approx(2 * chi)


def test_allocation_priorities_and_limits():
    alloc = Allocator(AIRFRAME)
    b, om_max = AIRFRAME.thrust_coeff_n_s2, AIRFRAME.rotor_speed_max_rad_s
    # A huge yaw torque near full thrust: thrust kept, yaw cut to the headroom.
    thrust = 0.9 * alloc.thrust_max
    o1, o2, _, _, flags = alloc.allocate(thrust, 0.0, 0.0, 5.0, thrust)
    assert flags & SAT_YAW and not flags & SAT_THRUST
    assert b * (o1 ** 2 + o2 ** 2) == pytest.approx(thrust)
    assert max(o1, o2) == pytest.approx(om_max)
    # Thrust beyond the rotors: clipped, flagged.
    o1, o2, _, _, flags = alloc.allocate(1e3, 0.0, 0.0, 0.0, 20.0)
    assert flags & SAT_THRUST and o1 == o2 == pytest.approx(om_max)
    # Torques beyond the travel; low measured thrust uses the floor.
    _, _, chi, ups, flags = alloc.allocate(20.0, 5.0, 5.0, 0.0, 0.0)
    assert flags & SAT_ROLL and flags & SAT_PITCH and flags & LOW_THRUST
    assert ups == AIRFRAME.mass_travel_m and chi == -AIRFRAME.mass_travel_m


def test_allocation_never_returns_nan_or_out_of_range():
    alloc = Allocator(AIRFRAME)
    rng = random.Random(7)
    specials = [math.nan, math.inf, -math.inf, 0.0, -0.0, 1e308, -1e308, 1e-308]
    lo, hi, travel = AIRFRAME.rotor_speed_min_rad_s, AIRFRAME.rotor_speed_max_rad_s, AIRFRAME.mass_travel_m
    for k in range(5000):
        args = [rng.choice(specials) if rng.random() < 0.2 else rng.uniform(-1e3, 1e3) for _ in range(5)]
        o1, o2, chi, ups, flags = alloc.allocate(*args)
        assert all(math.isfinite(v) for v in (o1, o2, chi, ups)), args
        assert lo <= o1 <= hi and lo <= o2 <= hi and abs(chi) <= travel and abs(ups) <= travel
        if not all(math.isfinite(a) for a in args):
            assert flags & INVALID_INPUT and chi == ups == 0.0


def test_controller_gives_a_safe_finite_command_on_nan_inputs():
    ctrl = Controller(AIRFRAME)
    hover = AIRFRAME.hover_rotor_speed_rad_s
    good = EstimatorState(0, (0.0, 0.0, -1.5), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                          (0.0, 0.0, 0.0), (0.0, 0.0), (hover, hover))
    ref = TrajectoryPoint((0.0, 0.0, -1.5))
    cmd = ctrl.update(good, ref, DT)
    assert cmd.rotor_speed_rad_s == pytest.approx((hover, hover), rel=1e-3)
    assert cmd.mass_position_m == pytest.approx((0.0, 0.0), abs=1e-9)
    bad_estimates = [dataclasses.replace(good, position_ned_m=(math.nan, 0.0, -1.5)),
                     dataclasses.replace(good, quaternion_wxyz=(math.inf, 0.0, 0.0, 0.0)),
                     dataclasses.replace(good, rotor_speed_rad_s=(math.nan, hover))]
    bad_refs = [TrajectoryPoint((0.0, math.nan, -1.5)), TrajectoryPoint((0.0, 0.0, -1.5), snap=(0.0, 0.0, math.inf)),
                TrajectoryPoint((0.0, 0.0, -1.5), yaw=math.nan)]
    for est, r in [(e, ref) for e in bad_estimates] + [(good, r) for r in bad_refs]:
        cmd = ctrl.update(est, r, DT)
        assert all(math.isfinite(v) for v in (*cmd.rotor_speed_rad_s, *cmd.mass_position_m))
        assert cmd.mass_position_m == (0.0, 0.0)
        assert ctrl.status.flags & INVALID_INPUT
    assert ctrl.status.invalid_inputs == len(bad_estimates) + len(bad_refs)
    for dt in (math.nan, -1.0, 0.0, math.inf):
        cmd = ctrl.update(good, ref, dt)
        assert all(math.isfinite(v) for v in (*cmd.rotor_speed_rad_s, *cmd.mass_position_m))
    baseline = PaperBaselineController(AIRFRAME)
    cmd = baseline.update(bad_estimates[0], ref, DT)
    assert cmd.mass_position_m == (0.0, 0.0) and baseline.status.flags & INVALID_INPUT


def test_controller_outputs_stay_in_range_under_random_states():
    ctrl = Controller(AIRFRAME)
    rng = random.Random(3)
    ref = paper_figure8(1.0)
    for k in range(3000):
        q = [rng.gauss(0, 1) for _ in range(4)]
        n = math.sqrt(sum(c * c for c in q))
        est = EstimatorState(k, tuple(rng.uniform(-50, 50) for _ in range(3)),
                             tuple(rng.uniform(-20, 20) for _ in range(3)), tuple(c / n for c in q), (0.0, 0.0, 0.0),
                             tuple(rng.uniform(-10, 10) for _ in range(3)),
                             (rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2)),
                             (rng.uniform(0, 280), rng.uniform(0, 280)))
        cmd = ctrl.update(est, ref.sample(rng.uniform(0, ref.duration_s)), DT)
        om, mass = cmd.rotor_speed_rad_s, cmd.mass_position_m
        assert all(0.0 <= o <= AIRFRAME.rotor_speed_max_rad_s for o in om)
        assert all(abs(m) <= AIRFRAME.mass_travel_m for m in mass)


# ---------------------------------------------------------------------------------------
# Tracking on the small 3-D model
# ---------------------------------------------------------------------------------------
@pytest.mark.slow
def test_paper_figure8_tracks_far_under_2cm_on_the_3d_model():
    ref = paper_figure8(0.4, loops=1, ramp_s=2 * math.pi / 0.4)
    times, errors, _ = _fly_simple(Controller(AIRFRAME), ref, AIRFRAME, ref.ramp_s + ref.period_s)
    rms, worst = _rms_max(times, errors, ref.ramp_s)
    print(f"\nours, w = 0.4, 3-D model: RMS {rms * 1e3:.2f} mm, max {worst * 1e3:.2f} mm")
    assert rms < 0.005 and worst < 0.01


@pytest.mark.slow
def test_omega_one_tracks_under_10cm_on_the_3d_model():
    ref = paper_figure8(1.0, loops=1)
    times, errors, _ = _fly_simple(Controller(AIRFRAME), ref, AIRFRAME, ref.ramp_s + ref.period_s)
    rms, worst = _rms_max(times, errors, ref.ramp_s)
    print(f"\nours, w = 1.0, 3-D model: RMS {rms * 1e3:.2f} mm, max {worst * 1e3:.2f} mm")
    assert rms < 0.02 and worst < 0.04


@pytest.mark.slow
@pytest.mark.parametrize("condition", ["cond1", "cond2", "cond3", "cond4", "cond1+cond2+cond3+cond4"])
def test_table1_conditions_are_rejected_by_the_integrators(condition):
    ref = paper_figure8(0.4, loops=1, ramp_s=2 * math.pi / 0.4)
    plant_airframe = apply_conditions(AIRFRAME, condition)
    times, errors, _ = _fly_simple(Controller(AIRFRAME), ref, plant_airframe, ref.ramp_s + ref.period_s)
    rms, worst = _rms_max(times, errors, ref.ramp_s)
    print(f"\nours, w = 0.4, {condition}: RMS {rms * 1e3:.2f} mm, max {worst * 1e3:.2f} mm")
    assert rms < 0.02


@pytest.mark.slow
def test_without_integral_action_the_tilted_thrust_leaves_an_offset():
    ref = Hover((0.0, 0.0, -1.5))
    params = defaults()
    params["CTL_INT_EN"] = 0
    times, errors, _ = _fly_simple(Controller(AIRFRAME, params), ref, apply_conditions(AIRFRAME, "cond3"), 20.0)
    assert errors[-1] > 0.05
    times, errors, _ = _fly_simple(Controller(AIRFRAME), ref, apply_conditions(AIRFRAME, "cond3"), 20.0)
    assert errors[-1] < 0.01


@pytest.mark.slow
@pytest.mark.parametrize("offset, roll", [((0.0, 1.0, 0.0), 0.0), ((3.0, 3.0, -1.0), 0.0), ((0.0, 0.0, 0.0), 0.15)])
def test_recovers_from_large_errors(offset, roll):
    """Position steps and a tilt disturbance stay within the slew-limited masses' reach."""
    ref = Hover((0.0, 0.0, -1.5))
    start = tuple(a + b for a, b in zip(ref.sample(0.0).position, offset))
    times, errors, tilt = _fly_simple(Controller(AIRFRAME), ref, AIRFRAME, 20.0, start=start, roll=roll)
    assert errors[-1] < 0.01
    assert tilt < 0.35


# ---------------------------------------------------------------------------------------
# The paper's baseline
# ---------------------------------------------------------------------------------------
def _planar_baseline_run(duration_s=60.0, dt=1e-3, servo_tau_s=0.04):
    """Eqs. 58-60 (paper frames: y, z up, phi) with a first-order servo; start at rest at the origin."""
    af = AIRFRAME
    m, g, mu, b = af.total_mass_kg, af.gravity_m_s2, af.mass_ratio, af.thrust_coeff_n_s2
    ixx = af.hover_inertia_kg_m2()[0]
    ctrl = PaperBaselineController(af)
    ref = paper_figure8(0.4, loops=duration_s * 0.4 / (2 * math.pi) + 1, ramp_s=0.0)
    y = z = phi = yd = zd = phid = ups = 0.0
    om = (0.0, 0.0)
    out = []
    for k in range(int(duration_s / dt)):
        t = k * dt
        # Our frames: east = y, down = -z, roll = -phi, p = -phi'.
        roll = -phi
        q = (math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0)
        est = EstimatorState(int(t * 1e6), (0.0, y, -z), (0.0, yd, -zd), q, (roll, 0.0, 0.0), (-phid, 0.0, 0.0),
                             (0.0, ups), om)
        cmd = ctrl.update(est, ref.sample(t), dt)
        om = cmd.rotor_speed_rad_s
        u1 = b * (om[0] ** 2 + om[1] ** 2)
        ups_cmd = cmd.mass_position_m[1]
        ydd = -math.sin(phi) * u1 / m
        zdd = math.cos(phi) * u1 / m - g
        phidd = -2 * mu * u1 * ups / ixx
        ups += dt * (ups_cmd - ups) / servo_tau_s
        y, z, phi = y + dt * yd, z + dt * zd, phi + dt * phid
        yd, zd, phid = yd + dt * ydd, zd + dt * zdd, phid + dt * phidd
        if z < 0.0:  # the ground
            z, zd = 0.0, max(zd, 0.0)
        target = ref.sample(t + dt).position
        out.append((t + dt, math.hypot(target[1] - y, -target[2] - z), ups))
    return np.array(out)


@pytest.mark.slow
def test_paper_baseline_reproduces_about_30cm_rms_on_the_planar_model():
    res = _planar_baseline_run()
    after = res[res[:, 0] >= 5.0]  # after the take-off transient from the ground
    rms, worst = float(np.sqrt(np.mean(after[:, 1] ** 2))), float(after[:, 1].max())
    mass = float(np.abs(res[res[:, 0] >= 15.0][:, 2]).max())
    print(f"\nbaseline, planar paper model: RMS {rms:.3f} m, max {worst:.3f} m, steady mass peak {mass * 1e3:.2f} mm")
    assert 0.25 < rms < 0.35
    assert 0.40 < worst < 0.50
    assert mass < 3e-3  # about a millimetre: a low-gain, feedback-only design


def test_paper_baseline_gain_and_frame_mapping():
    """Ours-frame response of the baseline has the paper's signs."""
    ctrl = PaperBaselineController(AIRFRAME)
    hover = AIRFRAME.hover_rotor_speed_rad_s
    level = EstimatorState(0, (0.0, 0.0, -1.5), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                           (0.0, 0.0, 0.0), (0.0, 0.0), (hover, hover))
    # Reference 0.1 m to the east: upsilon = +0.8165 * 0.1 (rolls right, towards it).
    cmd = ctrl.update(level, TrajectoryPoint((0.0, 0.1, -1.5)), DT)
    assert cmd.mass_position_m[1] == pytest.approx(PAPER_LQR_GAIN[1][0] * 0.1)
    # Reference 0.1 m higher: thrust offset u1 = 2.582 * 0.1.
    cmd = ctrl.update(level, TrajectoryPoint((0.0, 0.0, -1.6)), DT)
    thrust = AIRFRAME.thrust_coeff_n_s2 * sum(o * o for o in cmd.rotor_speed_rad_s)
    weight = AIRFRAME.total_mass_kg * AIRFRAME.gravity_m_s2
    assert thrust - weight == pytest.approx(PAPER_LQR_GAIN[0][1] * 0.1, rel=1e-6)
    # Rolled right (+roll = the paper's -phi): masses move left to roll back.
    rolled = dataclasses.replace(level, euler_rad=(0.05, 0.0, 0.0))
    cmd = ctrl.update(rolled, TrajectoryPoint((0.0, 0.0, -1.5)), DT)
    assert cmd.mass_position_m[1] == pytest.approx(PAPER_LQR_GAIN[1][2] * 0.05)
    assert cmd.mass_position_m[1] < 0.0


@pytest.mark.slow
def test_published_pitch_pid_is_unstable_with_the_servo_lag():
    """Documented defect: the authors' pitch PID only works with an ideal mass actuator."""
    import control

    kp, ki, kd, nf = PAPER_PITCH_PID
    iyy = AIRFRAME.hover_inertia_kg_m2()[1]
    gain = 2 * AIRFRAME.mass_ratio * AIRFRAME.total_mass_kg * AIRFRAME.gravity_m_s2 / iyy
    s = control.tf("s")
    pid = kp + ki / s + kd * nf * s / (s + nf)
    ideal = control.feedback(pid * gain / s ** 2, 1)
    servo = control.feedback(pid * gain / (s ** 2 * (AIRFRAME.servo_time_constant_s * s + 1)), 1)
    assert max(p.real for p in control.poles(ideal)) < 0.0
    assert max(p.real for p in control.poles(servo)) > 0.0
    # So the default baseline mirrors the roll LQR row onto pitch; it is stable on the 3-D model
    # (for small errors: like the roll row, it diverges from a 0.2 m step once the servo slews).
    assert defaults()["BASE_PITCH_MODE"] == 1
    times, errors, tilt = _fly_simple(PaperBaselineController(AIRFRAME), Hover((0.0, 0.0, -1.5)), AIRFRAME, 15.0,
                                      start=(0.02, 0.0, -1.5))
    assert errors[-1] < 1e-3 and tilt < 0.01
    params = defaults()
    params["BASE_PITCH_MODE"] = 0
    times, errors, tilt = _fly_simple(PaperBaselineController(AIRFRAME, params), Hover((0.0, 0.0, -1.5)), AIRFRAME,
                                      5.0, pitch=1e-3)
    assert tilt > 0.1  # the published PID limit-cycles, the masses slewing end to end


@pytest.mark.slow
def test_baseline_on_the_3d_model_is_an_order_of_magnitude_worse_than_ours():
    ref = paper_figure8(0.4, loops=1, ramp_s=2 * math.pi / 0.4)
    t_end = ref.ramp_s + ref.period_s
    t_b, e_b, _ = _fly_simple(PaperBaselineController(AIRFRAME), ref, AIRFRAME, t_end)
    t_o, e_o, _ = _fly_simple(Controller(AIRFRAME), ref, AIRFRAME, t_end)
    rms_b, _ = _rms_max(t_b, e_b, ref.ramp_s)
    rms_o, _ = _rms_max(t_o, e_o, ref.ramp_s)
    print(f"\n3-D model, w = 0.4: baseline RMS {rms_b:.3f} m, ours {rms_o * 1e3:.2f} mm")
    assert rms_b > 0.2 and rms_b > 20 * rms_o


# ---------------------------------------------------------------------------------------
# The project's plant (sitl.plant), truth feedback
# ---------------------------------------------------------------------------------------
def _fly_project_plant(controller, reference, condition=None):
    plant_mod = pytest.importorskip("sitl.plant")
    plant = plant_mod.Plant(AIRFRAME, condition=condition, position_ned_m=reference.start.position, on_ground=False)
    truth = plant.truth
    times, errors, mass = [], [], 0.0
    duration = reference.ramp_s + reference.loops * reference.period_s
    for k in range(int(round(duration / DT))):
        t = k * DT
        truth = plant.step(controller.update(_truth_estimate(truth), reference.sample(t), DT), DT)
        times.append(t + DT)
        errors.append(math.dist(truth.position_ned_m, reference.sample(t + DT).position))
        mass = max(mass, *(abs(v) for v in truth.mass_position_m))
    return np.array(times), np.array(errors), mass


def test_project_plant_paper_figure8():
    ref = paper_figure8(0.4, loops=1, ramp_s=2 * math.pi / 0.4)
    times, errors, _ = _fly_project_plant(Controller(AIRFRAME), ref)
    rms, worst = _rms_max(times, errors, ref.ramp_s)
    print(f"\nours, w = 0.4, sitl.plant: RMS {rms * 1e3:.2f} mm, max {worst * 1e3:.2f} mm")
    assert rms < 0.005 and worst < 0.01


def test_project_plant_omega_one():
    ref = paper_figure8(1.0, loops=1)
    times, errors, mass = _fly_project_plant(Controller(AIRFRAME), ref)
    rms, worst = _rms_max(times, errors, ref.ramp_s)
    print(f"\nours, w = 1.0, sitl.plant: RMS {rms * 1e3:.2f} mm, max {worst * 1e3:.2f} mm, mass peak {mass:.3f} m")
    assert rms < 0.03 and mass < 0.9 * AIRFRAME.mass_travel_m


def test_project_plant_all_conditions_and_baseline():
    ref = paper_figure8(0.4, loops=1, ramp_s=2 * math.pi / 0.4)
    times, errors, _ = _fly_project_plant(Controller(AIRFRAME), ref, "cond1+cond2+cond3+cond4")
    rms, _ = _rms_max(times, errors, ref.ramp_s)
    times, errors, _ = _fly_project_plant(PaperBaselineController(AIRFRAME), ref)
    rms_b, worst_b = _rms_max(times, errors, ref.ramp_s)
    print(f"\nsitl.plant, w = 0.4: ours (all conditions) RMS {rms * 1e3:.2f} mm; "
          f"baseline RMS {rms_b:.3f} m, max {worst_b:.3f} m")
    assert rms < 0.02
    assert 0.25 < rms_b < 0.4
