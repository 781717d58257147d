"""Physics of the 6-DOF plant: conservation laws, equilibrium, inertia, planar agreement, sign checks."""

import dataclasses
import math

import numpy as np
import pytest

from firmware_py.interface.airframe import reference_airframe
from firmware_py.interface.messages import ActuatorCommand
from sitl import dynamics as dyn
from sitl import kernel
from sitl.planar import PlanarModel, controllability_rank, observability_rank
from sitl.plant import BatchPlant, Plant, system_diagnostics

AF = reference_airframe()
P = dyn.params_from_airframe(AF)


def profile_kinematics(t):
    """Smooth, arbitrary mass profiles (rotors stopped) with analytic rates and accelerations."""
    chi = 0.12 * math.sin(1.7 * t) + 0.05 * math.sin(4.1 * t + 0.3)
    chid = 0.12 * 1.7 * math.cos(1.7 * t) + 0.05 * 4.1 * math.cos(4.1 * t + 0.3)
    chidd = -0.12 * 1.7**2 * math.sin(1.7 * t) - 0.05 * 4.1**2 * math.sin(4.1 * t + 0.3)
    ups = 0.15 * math.cos(2.3 * t) - 0.15
    upsd = -0.15 * 2.3 * math.sin(2.3 * t)
    upsdd = -0.15 * 2.3**2 * math.cos(2.3 * t)
    return (chi, chid, chidd, ups, upsd, upsdd, 0.0, 0.0, 0.0, 0.0)


def state_from_body(p, kin, position, velocity, quat, omega):
    """Integrator state (CoG, quaternion, H about the CoG in NED) from body-origin quantities."""
    mt = dyn.mass_terms(p, kin)
    inv = np.array([[mt[5], mt[8], mt[9]], [mt[8], mt[6], mt[10]], [mt[9], mt[10], mt[7]]])
    j = np.linalg.inv(inv)
    r = np.array(dyn.rotation_matrix(*quat)).reshape(3, 3)
    c = np.array(mt[:3])
    w = np.array(omega)
    h_body = j @ w + np.array(mt[11:14])
    v_c = np.array(velocity) + r @ (np.cross(w, c) + np.array([mt[3], mt[4], 0.0]))
    p_c = np.array(position) + r @ c
    return [*p_c.tolist(), *v_c.tolist(), *quat, *(r @ h_body).tolist()]


def body_points(p, y, kin):
    """NED positions of the five bodies' CoGs and their masses."""
    chi, ups = kin[0], kin[3]
    h = p.half_side_m
    mt = dyn.mass_terms(p, kin)
    r = np.array(dyn.rotation_matrix(*y[6:10])).reshape(3, 3)
    origin = np.array(y[0:3]) - r @ np.array(mt[:3])
    local = [(0, 0, p.body_cog_z_m), (chi, h, p.mass_plane_z_m), (h, ups, p.mass_plane_z_m),
             (chi, -h, p.mass_plane_z_m), (-h, ups, p.mass_plane_z_m)]
    masses = [p.body_mass_kg] + [p.moving_mass_kg] * 4
    return np.array([origin + r @ np.array(q) for q in local]), np.array(masses), r


def spinning_rotor_kinematics(t):
    """The mass profiles, plus rotors spinning up and down at different rates (no thrust)."""
    om1, om1d = 150.0 + 40.0 * math.sin(2.0 * t), 80.0 * math.cos(2.0 * t)
    om2, om2d = 120.0 - 30.0 * math.sin(3.0 * t), -90.0 * math.cos(3.0 * t)
    return profile_kinematics(t)[:6] + (om1, om1d, om2, om2d)


@pytest.mark.slow
@pytest.mark.parametrize("case", ["rotors off", "z offsets, spinning rotors"])
def test_free_fall_with_moving_masses_conserves_momentum(case):
    dt, steps = 1e-3, 5000
    p = dataclasses.replace(P, drag_x=0.0, drag_y=0.0, drag_z=0.0)  # a vacuum
    if case == "rotors off":
        profile = profile_kinematics
    else:
        # Rotor spin changes are internal torques: with no aerodynamic thrust or drag torque
        # (coefficients zeroed), the rotors' gyroscopic coupling must conserve H too.
        af = dataclasses.replace(AF, body_cog_z_m=0.03, mass_plane_z_m=-0.02)
        p = dataclasses.replace(dyn.params_from_airframe(af), drag_x=0.0, drag_y=0.0, drag_z=0.0,
                                thrust_coeff=0.0, drag_torque_coeff=0.0)
        profile = spinning_rotor_kinematics
    kin0 = profile(0.0)
    q0 = np.array([0.9, 0.1, -0.3, 0.2])
    q0 = tuple((q0 / np.linalg.norm(q0)).tolist())
    y = state_from_body(p, kin0, (0.0, 0.0, -1000.0), (1.0, -2.0, -3.0), q0, (0.8, -1.1, 2.5))
    y0 = list(y)
    d0 = system_diagnostics(p, y, kin0)
    h0 = np.array(d0["angular_momentum_cog_ned"])
    traj_points, traj_r, cog = [], [], []
    worst_h = 0.0
    for k in range(steps):
        t = k * dt
        kin = (profile(t), profile(t + dt / 2), profile(t + dt))
        y = dyn.rk4_step(p, y, dt, *kin, (0.0, 0.0, 0.0))
        d = system_diagnostics(p, y, kin[2])
        worst_h = max(worst_h, np.linalg.norm(np.array(d["angular_momentum_cog_ned"]) - h0) / np.linalg.norm(h0))
        pts, masses, r = body_points(p, y, kin[2])
        traj_points.append(pts)
        traj_r.append(r)
        cog.append(y[0:3])
    # Angular momentum by direct sum over the five bodies stays constant.
    assert worst_h < 1e-8
    # CoG follows the ballistic parabola (to integration tolerance).
    t_end = steps * dt
    expected = np.array(y0[0:3]) + np.array(y0[3:6]) * t_end + 0.5 * np.array([0, 0, p.gravity]) * t_end**2
    assert np.linalg.norm(np.array(cog[-1]) - expected) < 1e-8 * np.linalg.norm(expected)
    # Independent check from the bodies' positions alone: finite-difference velocities give
    # the same angular momentum about the mass-weighted centre at every sample.
    pts = np.array(traj_points)
    rs = np.array(traj_r)
    masses = np.array([p.body_mass_kg] + [p.moving_mass_kg] * 4)
    own = np.diag([AF.body_inertia_xx_kg_m2, AF.body_inertia_yy_kg_m2, AF.body_inertia_zz_kg_m2])
    own_m = np.eye(3) * AF.moving_mass_inertia_kg_m2
    rotor_axis = [rs[i] @ np.array([0.0, 0.0, p.rotor_inertia]) for i in range(len(rs))]
    worst_fd = 0.0
    for i in range(100, steps - 100, 450):
        v = (-pts[i + 2] + 8 * pts[i + 1] - 8 * pts[i - 1] + pts[i - 2]) / (12 * dt)
        rdot = (-rs[i + 2] + 8 * rs[i + 1] - 8 * rs[i - 1] + rs[i - 2]) / (12 * dt)
        wskew = rs[i].T @ rdot
        w = np.array([wskew[2, 1], wskew[0, 2], wskew[1, 0]])
        c = masses @ pts[i] / masses.sum()
        vc = masses @ v / masses.sum()
        h = sum(m * np.cross(x - c, vel - vc) for m, x, vel in zip(masses, pts[i], v))
        kin_i = profile((i + 1) * dt)
        h = h + rs[i] @ ((own + 4 * own_m) @ w) + rotor_axis[i] * (kin_i[6] - kin_i[8])
        worst_fd = max(worst_fd, np.linalg.norm(h - h0) / np.linalg.norm(h0))
    assert worst_fd < 1e-7


def test_hover_equilibrium_holds_still():
    plant = Plant(on_ground=False, position_ned_m=(1.0, -2.0, -3.0))
    omega = math.sqrt(AF.total_mass_kg * AF.gravity_m_s2 / (2 * AF.thrust_coeff_n_s2))
    assert omega == pytest.approx(AF.hover_rotor_speed_rad_s)
    for _ in range(2500):
        truth = plant.step(ActuatorCommand((omega, omega), (0.0, 0.0)), 0.004)
    assert np.allclose(truth.position_ned_m, (1.0, -2.0, -3.0), atol=1e-9)
    assert np.allclose(truth.velocity_ned_m_s, 0.0, atol=1e-9)
    assert np.allclose(truth.euler_rad, 0.0, atol=1e-12)
    assert np.allclose(truth.specific_force_imu_frd_m_s2, (0.0, 0.0, -AF.gravity_m_s2), atol=1e-9)


@pytest.mark.parametrize("z_offsets", [(0.0, 0.0), (0.03, -0.02)])
def test_inertia_about_cog_equals_parallel_axis_sum(z_offsets):
    rng = np.random.default_rng(3)
    af = dataclasses.replace(reference_airframe(), body_cog_z_m=z_offsets[0], mass_plane_z_m=z_offsets[1])
    p = dyn.params_from_airframe(af)
    zb, zm = z_offsets
    for _ in range(20):
        chi, ups, chid, upsd = rng.uniform(-0.2, 0.2, 4)
        kin = (chi, chid, 0.0, ups, upsd, 0.0, 0.0, 0.0, 0.0, 0.0)
        mt = dyn.mass_terms(p, kin)
        j = np.linalg.inv(np.array([[mt[5], mt[8], mt[9]], [mt[8], mt[6], mt[10]], [mt[9], mt[10], mt[7]]]))
        h = af.frame_side_m / 2
        m, mb = af.moving_mass_kg, af.body_mass_kg
        positions = np.array([(0, 0, zb), (chi, h, zm), (h, ups, zm), (chi, -h, zm), (-h, ups, zm)], dtype=float)
        rates = np.array([(0, 0, 0), (chid, 0, 0), (0, upsd, 0), (chid, 0, 0), (0, upsd, 0)], dtype=float)
        masses = np.array([mb, m, m, m, m])
        c = masses @ positions / masses.sum()
        cdot = masses @ rates / masses.sum()
        assert np.allclose(mt[:3], c) and np.allclose(mt[3:5], cdot[:2])
        if zb == zm == 0.0:
            assert np.allclose(c, [2 * af.mass_ratio * chi, 2 * af.mass_ratio * ups, 0.0])
        # Relative angular momentum about the CoG, by direct sum.
        h_rel = sum(mass * np.cross(pos - c, rate - cdot) for mass, pos, rate in zip(masses, positions, rates))
        assert np.allclose(mt[11:14], h_rel, atol=1e-15)
        direct = np.diag([af.body_inertia_xx_kg_m2, af.body_inertia_yy_kg_m2, af.body_inertia_zz_kg_m2])
        direct = direct + 4 * af.moving_mass_inertia_kg_m2 * np.eye(3)
        for mass, pos in zip(masses, positions):
            rr = pos - c
            direct = direct + mass * (rr @ rr * np.eye(3) - np.outer(rr, rr))
        assert np.allclose(j, direct, rtol=1e-12, atol=1e-15)
        if zb != 0.0 or zm != 0.0:
            continue
        # The paper's eq. 24 (with its sigma_7/sigma_8 slip in the xx and yy entries corrected).
        mu = af.mass_ratio
        ib = np.diag([af.body_inertia_xx_kg_m2, af.body_inertia_yy_kg_m2, af.body_inertia_zz_kg_m2])
        s1 = -4 * mu * chi * ups * (4 * m * mu - 2 * m + mb * mu)
        s2, s3 = 4 * mb * mu**2 * chi**2, 4 * mb * mu**2 * ups**2
        s4, s5 = 16 * m * mu**2 * chi**2, 16 * m * mu**2 * ups**2
        s6, s7, s8 = m * af.frame_side_m**2 / 2, 8 * m * mu * ups**2, 8 * m * mu * chi**2
        s9, s10 = 2 * m * chi**2, 2 * m * ups**2
        paper = ib + 4 * af.moving_mass_inertia_kg_m2 * np.eye(3) + np.array([
            [s10 + s6 + s5 + s3 - s7, s1, 0],
            [s1, s9 + s6 + s4 + s2 - s8, 0],
            [0, 0, m * af.frame_side_m**2 + s10 + s9 + s5 + s4 + s3 + s2 - s8 - s7],
        ])
        assert np.allclose(j, paper, rtol=1e-12, atol=1e-15)


def _planar_to_state(x, ups):
    """6-DOF state for planar coordinates (paper frames: y east, z up, phi = -roll)."""
    y, z, phi, yd, zd, phid = x
    roll = -phi
    quat = (math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0)
    kin = (0.0, 0.0, 0.0, ups, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    return state_from_body(P, kin, (0.0, y, -z), (0.0, yd, -zd), quat, (-phid, 0.0, 0.0)), kin


def test_planar_restriction_agrees_with_3dof_model():
    model = PlanarModel.from_airframe(AF)
    thrust = model.mass_kg * model.gravity_m_s2
    om = math.sqrt(thrust / (2 * AF.thrust_coeff_n_s2))
    dt = 1e-3

    def kin(t):
        ups = 0.004 * math.sin(3.0 * t)
        return (0.0, 0.0, 0.0, ups, 0.012 * math.cos(3.0 * t), -0.036 * math.sin(3.0 * t), om, 0.0, om, 0.0)

    x = [0.0, 1.5, 0.0, 0.0, 0.0, 0.0]
    y, _ = _planar_to_state(x, 0.0)
    worst = {"roll": 0.0, "y": 0.0}
    peak = {"roll": 0.0, "y": 0.0}
    for k in range(3000):
        t = k * dt
        y = dyn.rk4_step(P, y, dt, kin(t), kin(t + dt / 2), kin(t + dt), (0.0, 0.0, 0.0))
        x = model.step_rk4(x, (thrust, kin(t + dt / 2)[3]), dt)
        roll = math.atan2(2 * (y[6] * y[7] + y[8] * y[9]), 1 - 2 * (y[7] ** 2 + y[8] ** 2))
        worst["roll"] = max(worst["roll"], abs(roll - (-x[2])))
        worst["y"] = max(worst["y"], abs(y[1] - x[0]))
        peak["roll"] = max(peak["roll"], abs(x[2]))
        peak["y"] = max(peak["y"], abs(x[0]))
        assert abs(y[0]) < 1e-9  # no motion out of the plane
    # The neglected terms (inertia change, moving-mass momentum) are O(mu): a few percent.
    assert worst["roll"] < 0.03 * peak["roll"]
    assert worst["y"] < 0.03 * peak["y"]


def test_numerical_jacobian_at_hover_matches_eq70():
    model = PlanarModel.from_airframe(AF)
    a_paper, b_paper, c_paper, _ = model.linearize()
    thrust = model.mass_kg * model.gravity_m_s2

    def planar_rates(x, u):
        u1, ups = u
        om = math.sqrt(u1 / (2 * AF.thrust_coeff_n_s2))
        y, kin = _planar_to_state(x, ups)
        kin = kin[:6] + (om, 0.0, om, 0.0)
        mt = dyn.mass_terms(P, kin)
        dy, omega, _, torque, h_b = dyn.derivatives(P, y, mt, (0.0, 0.0, 0.0), want_forces=True)
        alpha = dyn.angular_acceleration(P, kin, mt, omega, torque, h_b)
        # Paper coordinates: y, z and phi of the CoG frame (origin and CoG coincide at ups = 0).
        return np.array([x[3], x[4], x[5], dy[4], -dy[5], -alpha[0]])

    x0, u0 = np.array([0.0, 1.5, 0.0, 0.0, 0.0, 0.0]), np.array([thrust, 0.0])
    eps = 1e-6
    a_num = np.column_stack([(planar_rates(x0 + eps * e, u0) - planar_rates(x0 - eps * e, u0)) / (2 * eps)
                             for e in np.eye(6)])
    b_num = np.column_stack([(planar_rates(x0, u0 + s * e) - planar_rates(x0, u0 - s * e)) / (2 * s)
                             for e, s in zip(np.eye(2), (1e-3, 1e-6))])
    assert np.allclose(a_num, a_paper, atol=1e-6)
    assert np.allclose(b_num, b_paper, rtol=1e-6, atol=1e-6)
    assert controllability_rank(a_paper, b_paper) == 6
    assert observability_rank(a_paper, c_paper) == 6


@pytest.mark.parametrize("axis", ["roll", "pitch"])
def test_mass_step_gives_torque_of_eq55(axis):
    plant = Plant(on_ground=False, position_ned_m=(0.0, 0.0, -5.0))
    om = AF.hover_rotor_speed_rad_s
    cmd = ActuatorCommand((om, om), (0.0, 0.02) if axis == "roll" else (0.02, 0.0))
    truth = plant.step(cmd, 0.2)
    chi, ups = truth.mass_position_m
    ixx, iyy, _ = AF.hover_inertia_kg_m2()
    mu = AF.mass_ratio
    if axis == "roll":
        expected = 2 * mu * truth.thrust_n * ups / ixx
        measured = truth.angular_acceleration_frd_rad_s2[0]
        assert ups > 0.019
    else:
        expected = -2 * mu * truth.thrust_n * chi / iyy
        measured = truth.angular_acceleration_frd_rad_s2[1]
        assert chi > 0.019
    assert measured * expected > 0
    assert measured == pytest.approx(expected, rel=0.02)
    # Roll right (positive) for masses moved right; nose down (negative pitch) for masses forward.
    truth = plant.step(cmd, 0.3)
    angle = truth.euler_rad[0] if axis == "roll" else truth.euler_rad[1]
    assert (angle > 0) if axis == "roll" else (angle < 0)


def test_imu_specific_force_matches_kinematics():
    plant = Plant(on_ground=False, position_ned_m=(0.0, 0.0, -5.0))
    om = AF.hover_rotor_speed_rad_s
    r_imu = np.array(AF.imu_position_m)
    samples = []
    # First-order servos change speed abruptly when their command changes (an impulse on the
    # body), so the command is held for 25 ms and the checks stay away from the changes.
    for k in range(400):
        j = k // 25
        cmd = ActuatorCommand((om * 1.05 + 5 * math.sin(j * 1.2), om * 1.05),
                              (0.05 * math.sin(j * 0.5), 0.04 * math.cos(j * 0.7)))
        truth = plant.step(cmd, 0.001)
        r = np.array(dyn.rotation_matrix(*truth.quaternion_wxyz)).reshape(3, 3)
        samples.append((np.array(truth.position_ned_m) + r @ r_imu, r, np.array(truth.specific_force_imu_frd_m_s2)))
    dt = 1e-3
    g = np.array([0.0, 0.0, AF.gravity_m_s2])
    for i in [i for i in range(50, 390) if 6 <= i % 25 <= 20][::7]:
        pos = [samples[i + k][0] for k in (-2, -1, 0, 1, 2)]
        acc = (-pos[4] + 16 * pos[3] - 30 * pos[2] + 16 * pos[1] - pos[0]) / (12 * dt * dt)
        expected = samples[i][1].T @ (acc - g)
        assert np.allclose(samples[i][2], expected, atol=2e-3)


def test_batch_plant_uses_the_same_equations():
    afs = [AF, AF]
    batch = BatchPlant(afs, altitude_m=2.0)
    single = Plant(on_ground=False, position_ned_m=(0.0, 0.0, -2.0))
    om = AF.hover_rotor_speed_rad_s
    for k in range(100):
        rotors = np.array([[om + 3.0, om - 2.0], [om, om]])
        masses = np.array([[0.01 * math.sin(k / 10), -0.02], [0.0, 0.0]])
        batch.step(rotors, masses, 0.004)
        single.step(ActuatorCommand(tuple(rotors[0]), tuple(masses[0])), 0.004)
    # Compiled, every vehicle of the batch follows exactly the trajectory of a Plant.
    tol = 0.0 if kernel.NATIVE is not None else 1e-12
    assert np.allclose(batch.cog_position_ned_m[0], single.state_vector[0:3], rtol=0.0, atol=tol)
    assert np.allclose(batch.quaternion_wxyz[0], single.state_vector[6:10], rtol=0.0, atol=tol)
    assert np.allclose(batch.cog_position_ned_m[1], [0.0, 0.0, -2.0], atol=1e-12)
