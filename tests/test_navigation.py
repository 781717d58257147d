"""References, their flatness map and the pre-flight feasibility check."""

import math
import time

import pytest

from firmware_py.interface.airframe import reference_airframe
from firmware_py.navigation import (
    FeasibilityLimits,
    Figure8,
    Hover,
    InfeasibleTrajectoryError,
    Land,
    Reference,
    TakeOff,
    TrajectoryError,
    TrajectoryPoint,
    WaypointPath,
    check_feasibility,
    flat_state,
    paper_figure8,
    smoothstep9,
)

AIRFRAME = reference_airframe()
G = AIRFRAME.gravity_m_s2


def _derivs(p: TrajectoryPoint):
    return [p.position, p.velocity, p.acceleration, p.jerk, p.snap]


def _check_derivatives(ref: Reference, times, h=1e-4, rtol=2e-4):
    """Each derivative (order 1..4) against a central difference of the one below it."""
    for t in times:
        lo, mid, hi = ref.sample(t - h), ref.sample(t), ref.sample(t + h)
        dl, dm, dh = _derivs(lo), _derivs(mid), _derivs(hi)
        for k in range(4):
            for i in range(3):
                fd = (dh[k][i] - dl[k][i]) / (2.0 * h)
                scale = max(1.0, max(abs(v) for v in dm[k + 1]))
                assert abs(fd - dm[k + 1][i]) <= rtol * scale, (t, k, i, fd, dm[k + 1][i])
        fd_yaw = (hi.yaw - lo.yaw) / (2.0 * h)
        assert abs(fd_yaw - mid.yaw_rate) <= rtol * max(1.0, abs(mid.yaw_rate))
        fd_yaw_rate = (hi.yaw_rate - lo.yaw_rate) / (2.0 * h)
        assert abs(fd_yaw_rate - mid.yaw_accel) <= rtol * max(1.0, abs(mid.yaw_accel))


def _check_continuity(ref: Reference, t_joint, eps=1e-7, tol=1e-5):
    """All derivatives up to snap agree on both sides of a joint."""
    a, b = _derivs(ref.sample(t_joint - eps)), _derivs(ref.sample(t_joint + eps))
    for k in range(5):
        for i in range(3):
            assert abs(a[k][i] - b[k][i]) <= tol * max(1.0, abs(a[k][i])), (t_joint, k, i, a[k][i], b[k][i])


def test_smoothstep9_derivatives_and_ends():
    h = 1e-5
    for tau in (0.05, 0.2, 0.5, 0.77, 0.95):
        d = smoothstep9(tau)
        lo, hi = smoothstep9(tau - h), smoothstep9(tau + h)
        for k in range(4):
            assert (hi[k] - lo[k]) / (2 * h) == pytest.approx(d[k + 1], rel=1e-6, abs=1e-6)
    assert smoothstep9(0.0) == (0.0, 0.0, 0.0, 0.0, 0.0)
    assert smoothstep9(1.0) == (1.0, 0.0, 0.0, 0.0, 0.0)
    for tau in (1e-6, 1 - 1e-6):  # every derivative tends to 0 at the ends (the 4th linearly)
        assert all(abs(v) < 0.02 for v in smoothstep9(tau)[1:])
    assert smoothstep9(0.5)[0] == pytest.approx(0.5)


@pytest.mark.parametrize("plane, heading", [("vertical", 0.0), ("vertical", 0.7), ("horizontal", -1.2)])
def test_figure8_derivatives_match_finite_differences(plane, heading):
    ref = Figure8((1.0, -2.0, -3.0), 0.8, 0.6, 0.9, loops=1, plane=plane, heading_rad=heading)
    r = ref.ramp_s
    times = [0.3 * r, 0.71 * r, r + 0.5, r + 0.6 * ref.period_s, ref.duration_s - 0.4 * r, ref.duration_s - 0.05 * r]
    _check_derivatives(ref, times)


def test_figure8_is_smooth_at_the_ramp_joints_and_starts_and_ends_at_rest():
    ref = paper_figure8(0.4, loops=1)
    for t in (ref.ramp_s, ref.duration_s - ref.ramp_s):
        _check_continuity(ref, t)
    for t in (0.0, 1e-6, ref.duration_s - 1e-6, ref.duration_s, ref.duration_s + 5.0, -1.0):
        p = ref.sample(t)
        assert p.position == pytest.approx((0.0, 0.0, -1.5), abs=1e-9)
        for v in _derivs(p)[1:]:
            assert max(abs(c) for c in v) < 1e-9


def test_paper_figure8_geometry():
    """The paper's case without ramp: east = sin(w t), altitude = 1.5 + sin(2 w t)."""
    ref = paper_figure8(0.4, loops=2, ramp_s=0.0)
    assert ref.duration_s == pytest.approx(2 * 2 * math.pi / 0.4)
    for t in (0.3, 2.0, 7.7, 13.1, 20.0):
        p = ref.sample(t)
        assert p.position[0] == pytest.approx(0.0, abs=1e-12)
        assert p.position[1] == pytest.approx(math.sin(0.4 * t), abs=1e-12)
        assert -p.position[2] == pytest.approx(1.5 + math.sin(0.8 * t), abs=1e-12)
        assert p.velocity[1] == pytest.approx(0.4 * math.cos(0.4 * t), abs=1e-12)
        assert p.acceleration[2] == pytest.approx(0.64 * math.sin(0.8 * t), abs=1e-12)
        assert p.yaw == 0.0
    # Horizontal plane at heading 90 deg: lateral axis points south, the second axis east.
    h = Figure8((0.0, 0.0, -2.0), 1.0, 0.5, 0.5, 1, "horizontal", math.pi / 2, ramp_s=0.0)
    p = h.sample(1.0)
    assert p.position[0] == pytest.approx(-math.sin(0.5), abs=1e-12)
    assert p.position[1] == pytest.approx(0.5 * math.sin(1.0), abs=1e-12)
    assert p.position[2] == pytest.approx(-2.0)


def test_waypoint_path_limits_derivatives_and_joints():
    wps = [(0.0, 0.0, -1.0, 0.0), (6.0, 0.0, -1.0), (6.0, 5.0, -2.0, 1.0), (0.0, 0.0, -1.0, -0.5)]
    path = WaypointPath(wps, speed_max_m_s=1.2, accel_max_m_s2=0.8, yaw_rate_max_rad_s=0.4)
    ts = [k * 0.01 for k in range(int(path.duration_s / 0.01) + 1)]
    speed = max(math.hypot(*path.sample(t).velocity) for t in ts)
    accel = max(math.hypot(*path.sample(t).acceleration) for t in ts)
    yaw_rate = max(abs(path.sample(t).yaw_rate) for t in ts)
    assert 1.0 < speed <= 1.2 + 1e-9
    assert accel <= 0.8 + 1e-6
    assert yaw_rate <= 0.4 + 1e-6
    # It passes through every waypoint at rest, and the joints are C4.
    t = 0.0
    for seg, wp in zip(path._segments, wps[1:]):
        t += seg.duration
        p = path.sample(t)
        assert p.position == pytest.approx(wp[:3], abs=1e-9)
        assert max(abs(v) for v in p.velocity) < 1e-9
        if t < path.duration_s:
            _check_continuity(path, t)
    _check_derivatives(path, [0.7, 2.3, path.duration_s * 0.5, path.duration_s - 0.9])
    assert path.end.yaw == pytest.approx(-0.5)


def test_take_off_and_land():
    up = TakeOff((1.0, 2.0, -0.12), 1.5, climb_speed_m_s=0.5, accel_max_m_s2=1.0, yaw_rad=0.3)
    assert up.start.position == pytest.approx((1.0, 2.0, -0.12))
    assert up.end.position == pytest.approx((1.0, 2.0, -1.5))
    downs = [up.sample(k * 0.05).position[2] for k in range(int(up.duration_s / 0.05) + 1)]
    assert all(b <= a + 1e-12 for a, b in zip(downs, downs[1:]))  # climbing only
    assert max(abs(up.sample(k * 0.05).velocity[2]) for k in range(100)) <= 0.5 + 1e-9
    assert up.sample(1.0).yaw == 0.3
    down = Land((1.0, 2.0, -1.5), descent_rate_m_s=0.3, accel_max_m_s2=0.5, ground_down_m=0.05)
    assert down.end.position[2] == pytest.approx(0.05)
    mid = down.sample(down.duration_s / 2)
    assert mid.velocity[2] == pytest.approx(0.3)  # cruising down at the rate
    with pytest.raises(TrajectoryError):
        TakeOff((0.0, 0.0, -2.0), 1.0)  # target below the start
    with pytest.raises(TrajectoryError):
        Land((0.0, 0.0, 0.5), ground_down_m=0.0)  # start below the ground


def test_hover():
    h = Hover((1.0, 2.0, -3.0), yaw_rad=0.5, duration_s=4.0)
    assert h.sample(0.0) == h.sample(3.0) == TrajectoryPoint((1.0, 2.0, -3.0), yaw=0.5)
    assert h.duration_s == 4.0
    assert Hover((0.0, 0.0, -1.0)).duration_s == math.inf


@pytest.mark.parametrize("build", [
    lambda: Hover((math.nan, 0.0, -1.5)),
    lambda: Hover((0.0, 0.0)),
    lambda: Figure8((0.0, 0.0, -1.5), omega_rad_s=math.nan),
    lambda: Figure8((0.0, 0.0, -1.5), omega_rad_s=0.0),
    lambda: Figure8((0.0, 0.0, -1.5), amplitude_lateral_m=-1.0),
    lambda: Figure8((0.0, 0.0, -1.5), amplitude_second_m=math.inf),
    lambda: Figure8((0.0, 0.0, -1.5), plane="diagonal"),
    lambda: Figure8((0.0, 0.0, -1.5), ramp_s=-1.0),
    lambda: WaypointPath([]),
    lambda: WaypointPath([(0.0, 0.0, 0.0), (1.0, math.nan, 0.0)]),
    lambda: WaypointPath([(0.0, 0.0, 0.0)], speed_max_m_s=0.0),
    lambda: TakeOff((0.0, 0.0, 0.0), math.nan),
])
def test_invalid_parameters_are_refused(build):
    with pytest.raises(TrajectoryError):
        build()


def test_flatness_matches_the_reference_attitude_derivatives():
    """Rates and angular acceleration from flatness vs finite differences of the attitude."""
    ref = Figure8((0.0, 0.0, -2.0), 1.0, 1.0, 1.2, loops=1, plane="vertical", heading_rad=0.4)
    yawing = WaypointPath([(0.0, 0.0, -1.0, 0.0), (2.0, 1.0, -1.5, 1.2)], 1.0, 1.0, 0.6)

    def flat(ref, t):
        p = ref.sample(t)
        return p, flat_state(*p.acceleration, *p.jerk, *p.snap, p.yaw, p.yaw_rate, p.yaw_accel, G)

    h = 1e-4
    for r, t in ((ref, ref.ramp_s + 1.3), (ref, 0.6 * ref.ramp_s), (yawing, 1.1), (yawing, 2.9)):
        p, f = flat(r, t)
        n, rot = f[0], f[2:11]
        # n z_b = g e3 - a
        for i in range(3):
            assert n * rot[3 * i + 2] == pytest.approx((0.0, 0.0, G)[i] - p.acceleration[i], abs=1e-9)
        # ZYX yaw of the rotation is the reference yaw.
        assert math.atan2(rot[3], rot[0]) == pytest.approx(p.yaw, abs=1e-9)
        (_, fm), (_, fp) = flat(r, t - h), flat(r, t + h)
        rm, rp = fm[2:11], fp[2:11]
        # R^T dR/dt = [w]x
        rdot = [(a - b) / (2 * h) for a, b in zip(rp, rm)]

        def m(i, j, mat):
            return mat[3 * i + j]
        omega_x = sum(m(k, 2, rot) * m(k, 1, rdot) for k in range(3))
        omega_y = sum(m(k, 0, rot) * m(k, 2, rdot) for k in range(3))
        omega_z = sum(m(k, 1, rot) * m(k, 0, rdot) for k in range(3))
        assert (omega_x, omega_y, omega_z) == pytest.approx(f[11:14], abs=2e-6)
        for i in range(3):
            assert (fp[11 + i] - fm[11 + i]) / (2 * h) == pytest.approx(f[14 + i], abs=2e-5)
        assert (fp[0] - fm[0]) / (2 * h) == pytest.approx(f[1], abs=1e-5)


def test_paper_figure8_is_feasible_and_cheap_to_sample():
    ref = paper_figure8(0.4)
    report = check_feasibility(ref, AIRFRAME)
    weight = AIRFRAME.total_mass_kg * G
    assert report.thrust_min_n < weight < report.thrust_max_n
    assert report.thrust_max_n == pytest.approx(AIRFRAME.total_mass_kg * (G + 4 * 0.4**2), rel=1e-3)
    assert report.upsilon_max_m < 2e-3 and report.chi_max_m < 1e-9
    start = time.perf_counter()
    for k in range(20000):
        ref.sample(50.0 + k * 1e-3)
    per_call_us = (time.perf_counter() - start) / 20000 * 1e6
    assert per_call_us < 50.0  # a few microseconds on an idle machine


def test_omega_one_is_feasible():
    report = check_feasibility(paper_figure8(1.0), AIRFRAME)
    assert report.mass_speed_max_m_s < 0.9 * AIRFRAME.servo_slew_m_s
    assert report.thrust_min_n > 0.3 * AIRFRAME.total_mass_kg * G


def test_omega_1_7_is_refused_because_thrust_reaches_zero_at_the_top():
    ref = paper_figure8(1.7)
    with pytest.raises(InfeasibleTrajectoryError) as info:
        check_feasibility(ref, AIRFRAME)
    err = info.value
    assert err.reason == "thrust"
    assert "thrust" in str(err) and "t =" in str(err)
    # The worst time is at the top of the figure (altitude highest, sin(2 w t) = 1).
    p = ref.sample(err.time_s)
    assert -p.position[2] - 1.5 > 0.9 * ref.envelope(err.time_s)[0]


def test_non_finite_references_are_refused():
    class Broken(Reference):
        duration_s = 5.0

        def sample(self, t_s):
            return TrajectoryPoint((0.0, 0.0, -1.0 if t_s < 2.0 else math.nan))

    with pytest.raises(InfeasibleTrajectoryError) as info:
        check_feasibility(Broken(), AIRFRAME)
    assert info.value.reason == "non-finite"
    assert 2.0 <= info.value.time_s <= 2.02

    class NoDuration(Broken):
        duration_s = math.nan

    with pytest.raises(InfeasibleTrajectoryError):
        check_feasibility(NoDuration(), AIRFRAME)


def test_fast_horizontal_figure8_is_refused_for_the_masses():
    ref = Figure8((0.0, 0.0, -2.0), 2.0, 2.0, 1.6, plane="horizontal")
    with pytest.raises(InfeasibleTrajectoryError) as info:
        check_feasibility(ref, AIRFRAME)
    checks = {v.check for v in info.value.violations}
    assert {"mass travel", "mass slew"} & checks


def test_feasibility_margins_are_configurable():
    ref = paper_figure8(1.0)
    with pytest.raises(InfeasibleTrajectoryError) as info:
        check_feasibility(ref, AIRFRAME, FeasibilityLimits(slew_frac=0.5))
    assert info.value.reason == "mass slew"
    with pytest.raises(ValueError):
        FeasibilityLimits(travel_frac=math.nan)
    limits = FeasibilityLimits.from_params({"FEAS_THR_MIN": 0.2, "FEAS_THR_MAX": 0.95, "FEAS_TILT_MAX": 0.5,
                                            "FEAS_TRAVEL": 0.7, "FEAS_SLEW": 0.9, "FEAS_YAW": 0.8})
    assert limits.travel_frac == 0.7
