"""An independent re-implementation of the authors' closed loop: the paper's 6-DOF model, their LQR and PID.

Written from the paper (Darvishpoor, Roshanian, Tayefi 2020, sec. 3-6) and the parameters of
their Simulink model (airframe-reference.md), without any of the flight stack's code: it
checks the ``authors`` setting of ``mmc-gcs paper`` (issue 13). The experiment is theirs:
no ground, the vehicle at rest at the origin, the reference y = sin 0.4 t, z = 1.5 + sin 0.8 t
applied from t = 0, the gain K on X_d - X (zero attitude and rate set-points), u1 about M g
with the nominal mass, Omega = sqrt(u1 / 2b), the published PID from pitch to chi, a plain
first-order servo (time constant :data:`SERVO_TAU_S`, travel +-l/2) and Table 1's conditions
acting on the plant only. ``python bench/authors_model.py`` prints the RMS error per condition
over t = 20-35.7 s.

Model (frames as the paper's: inertial z up; body x, y, z with thrust along +z):

* translation: eq. 48 (its left-hand ``chi''`` read as x''), the moving-mass and
  ``d/dt (omega x r_c)`` terms included, air drag neglected as in the paper;
* rotation: eq. 49, ``d/dt (I_s omega + h) = M_t + M_r`` in the CoG frame, with I_s and its
  derivative from the parallel-axis sums of eqs. 14-23 (the printed expansion, eq. 57, has
  sign slips), ``h = sum r_n x L_n = (0, 0, 4 m mu (Upsilon chi' - chi Upsilon'))`` (eq. 53),
  ``M_t = -r_c x F_r`` (eq. 55), ``M_r = d (Omega_1^2 - Omega_2^2) k`` (zero: equal rotors);
* kinematics: ZYX Euler angles (eqs. 6-8);
* actuators: rotors without lag (the Simulink model sets Omega directly); servos
  ``x' = (sat(u) - x) / tau``, their acceleration ``(sat(u)' - x') / tau`` from the
  derivative of the (continuous) control law, approximated by three fixed-point iterations
  because the accelerations it needs depend, through the mass terms, on the servo
  accelerations. That coupling is not weak: the frame's recoil ``-2 mu Upsilon''`` in y''
  reaches u2' through the velocity gain K[1][3], a loop gain of ``2 mu K[1][3] / tau`` (0.94
  nominal, 1.11 under cond2), so the model carries only part of the recoil. Solved exactly,
  the RMS over the window is the same to 1e-4 (nominal, cond1, cond3, cond4); under cond2 the
  exact continuous-time loop cannot be integrated (RK45 does not reach t = 0.3 s): the law
  feeds back the frame-centre velocity, which holds the recoil ``-2 mu Upsilon'``, and so
  gives the servo an effective time constant ``tau - 2 mu K[1][3]``, 2.5 ms nominal and
  negative (-4 ms, unstable) under cond2 (docs/control.md sec. 9);
* the start: the masses' speed jumps at t = 0 (the law's step into a first-order servo) and
  the frame's recoil at that instant is not applied; with it the first 0.3 s differ (peak
  roll) but not the RMS over the window (to 1e-4).

Condition 3 tilts the thrust axis by 5 deg about the body x axis (towards +y body). The
controller's X uses phi and its rate p: in this experiment theta = psi = q = r = 0 hold
exactly (nothing excites the longitudinal and yaw channels), so p is phi'.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.integrate import solve_ivp

__all__ = ["AuthorsParams", "CONDITIONS", "K", "PID", "SERVO_TAU_S", "WINDOW_S", "rms_error", "simulate"]

#: The authors' LQR gain on X' = X_d - X, X = [y, z, phi, y', z', phi'] (airframe-reference.md).
K = np.array([[0.0, 2.58199, 0.0, 0.0, 3.21475, 0.0],
              [0.81650, 0.0, -3.34097, 0.75021, 0.0, -0.86476]])
#: Their pitch PID (parallel, filtered derivative): P, I, D, N.
PID = (22.7153635435292, 3.4696232596597, 29.1878113477728, 31.6784346154391)
#: First-order servo time constant (s): the paper gives none; the stack's airframe assumes 0.04 s.
SERVO_TAU_S = 0.04
#: The measured window (s after the start): one loop after 20 s.
WINDOW_S = (20.0, 20.0 + 2.0 * math.pi / 0.4)


@dataclass(frozen=True)
class AuthorsParams:
    """The plant's parameters (the InitFcn of their Simulink model)."""

    body_kg: float = 1.8
    moving_kg: float = 0.05
    body_inertia: tuple[float, float, float] = (0.1, 0.1, 0.01)
    moving_inertia: float = 1e-4
    side_m: float = 0.4
    thrust_coeff: float = 2.5e-4
    drag_coeff: float = 3.5e-5
    gravity: float = 9.81
    tilt_rad: float = 0.0
    servo_tau_s: float = SERVO_TAU_S

    @property
    def total_kg(self) -> float:
        return self.body_kg + 4.0 * self.moving_kg


NOMINAL = AuthorsParams()
#: Table 1 on the plant (the controller keeps the nominal M and b).
CONDITIONS = {
    "nominal": NOMINAL,
    "cond1": replace(NOMINAL, body_kg=NOMINAL.body_kg * 1.10),
    "cond2": replace(NOMINAL, moving_kg=NOMINAL.moving_kg * 1.20),
    "cond3": replace(NOMINAL, tilt_rad=math.radians(5.0)),
    "cond4": replace(NOMINAL, thrust_coeff=NOMINAL.thrust_coeff * 0.9, drag_coeff=NOMINAL.drag_coeff * 0.9),
}


def reference(t: float, omega: float = 0.4) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """X_d and its derivative: y = sin w t, z = 1.5 + sin 2w t, zero attitude and rate."""
    s1, c1, s2, c2 = math.sin(omega * t), math.cos(omega * t), math.sin(2 * omega * t), math.cos(2 * omega * t)
    xd = (s1, 1.5 + s2, 0.0, omega * c1, 2 * omega * c2, 0.0)
    xd_dot = (omega * c1, 2 * omega * c2, 0.0, -omega**2 * s1, -4 * omega**2 * s2, 0.0)
    return xd, xd_dot


def _rot(phi: float, theta: float, psi: float) -> tuple[tuple[float, float, float], ...]:
    """Body to inertial, ZYX."""
    cf, sf, ct, st, cp, sp = math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta), math.cos(psi), math.sin(psi)
    return ((ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp),
            (ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp),
            (-st, sf * ct, cf * ct))


def _cross(a, b) -> tuple[float, float, float]:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _matvec(m, v) -> tuple[float, float, float]:
    return tuple(m[i][0] * v[0] + m[i][1] * v[1] + m[i][2] * v[2] for i in range(3))


def _inverse(m) -> list[list[float]]:
    (a, b, c), (d, e, f), (g, h, i) = m
    co = [[e * i - f * h, c * h - b * i, b * f - c * e],
          [f * g - d * i, a * i - c * g, c * d - a * f],
          [d * h - e * g, b * g - a * h, a * e - b * d]]
    det = a * co[0][0] + b * co[1][0] + c * co[2][0]
    return [[x / det for x in row] for row in co]


def _inertia(p: AuthorsParams, chi: float, ups: float, chi_d: float, ups_d: float):
    """I_s about the CoG and its time derivative (parallel-axis sums of eqs. 14-23), as 3x3 lists."""
    m, mu, half = p.moving_kg, p.moving_kg / p.total_kg, p.side_m / 2.0
    rc = (2 * mu * chi, 2 * mu * ups, 0.0)
    rc_d = (2 * mu * chi_d, 2 * mu * ups_d, 0.0)
    bodies = [(p.body_kg, (-rc[0], -rc[1], 0.0), (-rc_d[0], -rc_d[1], 0.0))]
    for r0, r0_d in (((chi, half), (chi_d, 0.0)), ((half, ups), (0.0, ups_d)),
                     ((chi, -half), (chi_d, 0.0)), ((-half, ups), (0.0, ups_d))):
        bodies.append((m, (r0[0] - rc[0], r0[1] - rc[1], 0.0), (r0_d[0] - rc_d[0], r0_d[1] - rc_d[1], 0.0)))
    ib = p.body_inertia
    inertia = [[ib[0] + 4 * p.moving_inertia, 0.0, 0.0], [0.0, ib[1] + 4 * p.moving_inertia, 0.0],
               [0.0, 0.0, ib[2] + 4 * p.moving_inertia]]
    inertia_d = [[0.0] * 3 for _ in range(3)]
    for mass, r, r_d in bodies:
        rr = r[0] * r[0] + r[1] * r[1] + r[2] * r[2]
        rrd = 2.0 * (r[0] * r_d[0] + r[1] * r_d[1] + r[2] * r_d[2])
        for i in range(3):
            for j in range(3):
                inertia[i][j] += mass * ((rr if i == j else 0.0) - r[i] * r[j])
                inertia_d[i][j] += mass * ((rrd if i == j else 0.0) - r_d[i] * r[j] - r[i] * r_d[j])
    return inertia, inertia_d


class _ClosedLoop:
    """State: x, y, z, vx, vy, vz (inertial), phi, theta, psi, p, q, r, chi, Upsilon, PID integral, PID filter."""

    def __init__(self, plant: AuthorsParams, omega: float = 0.4, controller: AuthorsParams = NOMINAL) -> None:
        self.p = plant
        self.omega = omega
        self.mass_nominal = controller.total_kg
        self.b_nominal = controller.thrust_coeff
        self.travel = plant.side_m / 2.0
        self.calls = 0

    def derivative(self, t: float, s) -> np.ndarray:
        self.calls += 1
        p, travel = self.p, self.travel
        (x, y, z, vx, vy, vz, phi, theta, psi, pq, qq, rr, chi, ups, pid_int, pid_filt) = (float(v) for v in s)
        xd, xd_dot = reference(t, self.omega)
        err = (xd[0] - y, xd[1] - z, xd[2] - phi, xd[3] - vy, xd[4] - vz, xd[5] - pq)
        k1, k2 = K
        u1 = sum(k * e for k, e in zip(k1, err))
        u2 = sum(k * e for k, e in zip(k2, err))
        # Omega_i^2 = u1 / (2 b_nominal) about M g (nominal M); the plant's b makes the thrust.
        thrust = 2.0 * p.thrust_coeff * max(self.mass_nominal * p.gravity + u1, 0.0) / (2.0 * self.b_nominal)
        ups_c = min(max(u2, -travel), travel)
        kp, ki, kd, nf = PID
        e_theta = -theta
        d_out = nf * (kd * e_theta - pid_filt)
        chi_pid = kp * e_theta + ki * pid_int + d_out
        chi_c = min(max(chi_pid, -travel), travel)
        tau = p.servo_tau_s
        chi_d, ups_d = (chi_c - chi) / tau, (ups_c - ups) / tau
        mu, m, big_m = p.moving_kg / p.total_kg, p.moving_kg, p.total_kg
        inertia, inertia_d = _inertia(p, chi, ups, chi_d, ups_d)
        inv = _inverse(inertia)
        st_, ct_ = math.sin(p.tilt_rad), math.cos(p.tilt_rad)
        f_body = (0.0, thrust * st_, thrust * ct_)
        m_t = _cross((-2 * mu * chi, -2 * mu * ups, 0.0), f_body)
        w = (pq, qq, rr)
        h = (0.0, 0.0, 4 * m * mu * (ups * chi_d - chi * ups_d))
        iw = _matvec(inertia, w)
        idw = _matvec(inertia_d, w)
        gyro = _cross(w, iw)
        wh = _cross(w, h)
        rhs0 = tuple(m_t[i] - idw[i] - gyro[i] - wh[i] for i in range(3))
        rot = _rot(phi, theta, psi)
        dirn = (rot[0][1] * st_ + rot[0][2] * ct_, rot[1][1] * st_ + rot[1][2] * ct_, rot[2][1] * st_ + rot[2][2] * ct_)
        chi_dd, ups_dd = -chi_d / tau, -ups_d / tau
        e_theta_dot = -(qq * math.cos(phi) - rr * math.sin(phi))
        chi_cmd_dot = kp * e_theta_dot + ki * e_theta + nf * (kd * e_theta_dot - d_out)
        ups_free, chi_free = abs(u2) < travel, abs(chi_pid) < travel
        for _ in range(3):  # the servo accelerations need the state's and vice versa (see the module docstring)
            hd_z = 4 * m * mu * (ups * chi_dd - chi * ups_dd)
            rhs = (rhs0[0], rhs0[1], rhs0[2] - hd_z)
            pd, qd, rd = _matvec(inv, rhs)
            ax = (thrust / big_m * dirn[0] - mu * (2 * chi_dd - 2 * rr * ups_d)
                  - (-2 * rd * mu * ups - 2 * rr * mu * ups_d)
                  - (2 * mu * ups * pq * qq - 2 * mu * chi * qq**2 - 2 * mu * chi * rr**2))
            ay = (thrust / big_m * dirn[1] - mu * (2 * ups_dd + 2 * rr * chi_d)
                  - (2 * rd * mu * chi + 2 * rr * mu * chi_d)
                  - (-2 * mu * ups * qq**2 - 2 * mu * ups * pq**2 - 2 * mu * chi * pq * qq))
            az = (thrust / big_m * dirn[2] - p.gravity - mu * (2 * pq * ups_d - 2 * qq * chi_d)
                  - (2 * pd * mu * ups - 2 * qd * mu * chi + 2 * pq * mu * ups_d - 2 * qq * mu * chi_d)
                  - (2 * mu * ups * qq * rr + 2 * mu * chi * pq * rr))
            x_dot = (vy, vz, pq, ay, az, pd)
            u2_dot = sum(k * (a - b) for k, a, b in zip(k2, xd_dot, x_dot))
            ups_dd = ((u2_dot if ups_free else 0.0) - ups_d) / tau
            chi_dd = ((chi_cmd_dot if chi_free else 0.0) - chi_d) / tau
        tt, ct = math.tan(theta), math.cos(theta)
        sp, cp = math.sin(phi), math.cos(phi)
        return np.array([vx, vy, vz, ax, ay, az, pq + (qq * sp + rr * cp) * tt, qq * cp - rr * sp,
                         (qq * sp + rr * cp) / ct, pd, qd, rd, chi_d, ups_d, e_theta, d_out])


def simulate(condition: str = "nominal", t_end_s: float = WINDOW_S[1], omega: float = 0.4,
             rate_hz: float = 50.0, servo_tau_s: float = SERVO_TAU_S, hover_start: bool = False) -> dict[str, np.ndarray]:
    """Fly the authors' experiment under a condition; returns time, position, reference, masses (50 Hz samples).

    ``hover_start``: start at rest at the origin in the perturbed plant's hover attitude (under
    cond3 rolled so that the tilted thrust is vertical) instead of level (the paper's X(0) = 0).
    """
    plant = replace(CONDITIONS[condition], servo_tau_s=servo_tau_s)
    loop = _ClosedLoop(plant, omega)
    t_eval = np.arange(0.0, t_end_s + 1e-9, 1.0 / rate_hz)
    state = np.zeros(16)
    if hover_start:
        state[6] = plant.tilt_rad  # thrust direction (0, sin a, cos a) rolled by a is vertical
    sol = solve_ivp(loop.derivative, (0.0, t_end_s), state, method="RK45", t_eval=t_eval, rtol=1e-7, atol=1e-9)
    if not sol.success:
        raise RuntimeError(f"{condition}: integration failed: {sol.message}")
    ref = np.array([reference(t, omega)[0][:2] for t in sol.t])
    return {"time_s": sol.t, "y_m": sol.y[1], "z_m": sol.y[2], "ref_y_m": ref[:, 0], "ref_z_m": ref[:, 1],
            "roll_rad": sol.y[6], "pitch_rad": sol.y[7], "upsilon_m": sol.y[13], "chi_m": sol.y[12],
            "x_m": sol.y[0]}


def rms_error(run: dict[str, np.ndarray], window_s: tuple[float, float] = WINDOW_S) -> dict[str, float]:
    """RMS and max of the 3-D position error, mean vertical error (sag) and mass peak over the window."""
    t = run["time_s"]
    sel = (t >= window_s[0] - 1e-9) & (t <= window_s[1] + 1e-9)
    ey, ez, ex = run["y_m"][sel] - run["ref_y_m"][sel], run["z_m"][sel] - run["ref_z_m"][sel], run["x_m"][sel]
    norm = np.sqrt(ex**2 + ey**2 + ez**2)
    return {"rmse_m": float(np.sqrt(np.mean(norm**2))), "max_error_m": float(np.max(norm)),
            "sag_m": float(-np.mean(ez)), "mass_peak_m": float(np.max(np.abs(run["upsilon_m"][sel]))),
            "tilt_max_rad": float(np.max(np.abs(run["roll_rad"])))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--servo-tau", type=float, default=SERVO_TAU_S, help="servo time constant (s)")
    parser.add_argument("--hover-start", action="store_true",
                        help="start in the perturbed plant's hover attitude (cond3: rolled 5 deg) instead of level")
    args = parser.parse_args(argv)
    print(f"{'condition':<9} {'RMS (m)':>8} {'max (m)':>8} {'sag (m)':>8} {'mass peak (m)':>14}")
    for name in CONDITIONS:
        r = rms_error(simulate(name, servo_tau_s=args.servo_tau, hover_start=args.hover_start))
        print(f"{name:<9} {r['rmse_m']:8.4f} {r['max_error_m']:8.4f} {r['sag_m']:8.4f} {r['mass_peak_m']:14.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
