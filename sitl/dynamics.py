"""The 6-DOF equations of motion of the moving-mass bi-rotor: the one source of truth.

docs/model.md derives every line of this module. In short: the state is the position and
velocity of the system's centre of gravity (NED), the body attitude quaternion (FRD to
NED) and the system's angular momentum about the CoG expressed in NED. The moving-mass
and rotor coordinates are *driven*: their positions, rates and accelerations are given
functions of time (the actuator models of :mod:`sitl.actuators`, or any profile), so
they are not integrated here. Then, exactly,

    M  dv_c/dt = F_ext                      (thrust, drag, gravity, ground)
       dH_c/dt = tau_c                      (external torques about the CoG)
    omega      = J_c^-1 (R^T H_c - h_rel)   (h_rel: masses' and rotors' relative momentum)

with J_c the inertia about the CoG (parallel-axis sum over the five bodies) and
h_rel = sum m_k rho_k x rho_k' + J_r (Omega_1 - Omega_2) z.

Every function is written with scalar arithmetic only, so it runs on Python floats (one
vehicle, fastest) and, unchanged, on numpy arrays (a batch of vehicles): the few
non-arithmetic operations come from an ``ops`` namespace, :data:`SCALAR_OPS` or
:data:`ARRAY_OPS`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Sequence

import numpy as np

from firmware_py.codegen import FLOAT_OPS
from firmware_py.codegen.rotation import normalised, rotation_matrix
from firmware_py.interface.airframe import Airframe

__all__ = [
    "ARRAY_OPS",
    "SCALAR_OPS",
    "DynamicsParams",
    "Kinematics",
    "MassTerms",
    "angular_acceleration",
    "derivatives",
    "mass_terms",
    "params_from_airframe",
    "rk4_step",
    "rk4_step_terms",
    "rotation_matrix",
]


SCALAR_OPS = FLOAT_OPS
"""Operations for one vehicle on Python floats (:data:`firmware_py.codegen.FLOAT_OPS`).

``cond(c, f, g, args)`` is ``f(*args)`` if ``c`` else ``g(*args)``: only the branch taken
is evaluated (a C ``if`` once compiled, see :mod:`firmware_py.codegen`); ``where`` evaluates both
sides. Branch inputs go in ``args``, not in a closure (captured locals are slow in CPython).
"""

ARRAY_OPS = SimpleNamespace(
    sqrt=np.sqrt, exp=np.exp, relu=lambda x: np.maximum(x, 0.0), minimum=np.minimum, maximum=np.maximum,
    any=np.any, all=np.all, where=np.where, cond=FLOAT_OPS.cond,
)
"""The same operations, element-wise on numpy arrays (a batch of vehicles)."""


@dataclass(frozen=True, slots=True)
class DynamicsParams:
    """Plant constants in the form the equations use (all plain floats).

    Built by :func:`params_from_airframe`; the Table 1 perturbations of
    :mod:`firmware_py.interface.conditions` act on the airframe before this conversion.
    """

    total_mass_kg: float
    body_mass_kg: float
    moving_mass_kg: float
    inertia_const_xx: float  # body + 4 moving-mass own inertias, kg m^2
    inertia_const_yy: float
    inertia_const_zz: float
    half_side_m: float
    body_cog_z_m: float
    mass_plane_z_m: float
    thrust_coeff: float  # b * efficiency
    drag_torque_coeff: float  # d * efficiency
    tilt_sin: float
    tilt_cos: float
    rotor_inertia: float
    drag_x: float
    drag_y: float
    drag_z: float
    gravity: float
    imu_x: float
    imu_y: float
    imu_z: float
    gear_height_m: float
    ground_stiffness_n_m: float  # per foot
    ground_damping_n_s_m: float  # per foot
    ground_friction: float  # Coulomb coefficient
    ground_friction_damping_n_s_m: float  # viscous regularisation per foot
    contact_reach_m: float  # CoG-to-foot distance bound: below this height contact is checked
    cog_shift_per_m: float  # k = 2 m / M: CoG shift per metre of mass displacement
    cog_z_m: float  # CoG height (FRD z), independent of the mass displacements
    inertia0_xx: float  # J_c with the masses centred
    inertia0_yy: float
    inertia0_zz: float
    inertia_per_m2: float  # 2 m - M k^2: d(J_c,xx)/d(ups^2), d(J_c,yy)/d(chi^2)
    product_per_m2: float  # M k^2: J_c,xy = M k^2 chi ups
    cross_per_m: float  # M k cz - 2 m zm: J_c,xz = chi * this, and the z-offset momentum terms


def params_from_airframe(airframe: Airframe, ground_natural_freq_rad_s: float = 50.0,
                         ground_damping_ratio: float = 2.0) -> DynamicsParams:
    """Convert an airframe into the equations' constants.

    Parameters
    ----------
    airframe : Airframe
    ground_natural_freq_rad_s : float
        Natural frequency of the vehicle on its four compliant feet.
    ground_damping_ratio : float
        Damping ratio of the feet. Above about 1.5 the one-sided contact (the ground can
        push, never pull) does not rebound even after a 6.5 m/s touchdown.
    """
    m_total = airframe.total_mass_kg
    k_foot = m_total * ground_natural_freq_rad_s**2 / 4.0
    c_foot = 2.0 * ground_damping_ratio * ground_natural_freq_rad_s * m_total / 4.0
    tilt = math.radians(airframe.rotor_tilt_deg)
    own = 4.0 * airframe.moving_mass_inertia_kg_m2
    m, zm, zb = airframe.moving_mass_kg, airframe.mass_plane_z_m, airframe.body_cog_z_m
    k = 2.0 * m / m_total
    cz = (4.0 * m * zm + airframe.body_mass_kg * zb) / m_total
    spread = 2.0 * m * (airframe.frame_side_m / 2.0) ** 2  # masses 1, 3 about x (or 2, 4 about y)
    szz = 4.0 * m * zm * zm + airframe.body_mass_kg * zb * zb - m_total * cz * cz
    return DynamicsParams(
        total_mass_kg=m_total,
        body_mass_kg=airframe.body_mass_kg,
        moving_mass_kg=airframe.moving_mass_kg,
        inertia_const_xx=airframe.body_inertia_xx_kg_m2 + own,
        inertia_const_yy=airframe.body_inertia_yy_kg_m2 + own,
        inertia_const_zz=airframe.body_inertia_zz_kg_m2 + own,
        half_side_m=airframe.frame_side_m / 2.0,
        body_cog_z_m=airframe.body_cog_z_m,
        mass_plane_z_m=airframe.mass_plane_z_m,
        thrust_coeff=airframe.thrust_coeff_n_s2 * airframe.rotor_efficiency,
        drag_torque_coeff=airframe.drag_torque_coeff_n_m_s2 * airframe.rotor_efficiency,
        tilt_sin=math.sin(tilt),
        tilt_cos=math.cos(tilt),
        rotor_inertia=airframe.rotor_inertia_kg_m2,
        drag_x=airframe.drag_x_n_s2_m2,
        drag_y=airframe.drag_y_n_s2_m2,
        drag_z=airframe.drag_z_n_s2_m2,
        gravity=airframe.gravity_m_s2,
        imu_x=airframe.imu_x_m,
        imu_y=airframe.imu_y_m,
        imu_z=airframe.imu_z_m,
        gear_height_m=airframe.gear_height_m,
        ground_stiffness_n_m=k_foot,
        ground_damping_n_s_m=c_foot,
        ground_friction=0.6,
        ground_friction_damping_n_s_m=c_foot,
        contact_reach_m=(math.hypot(airframe.frame_side_m / 2.0 + airframe.mass_travel_m,
                                    airframe.frame_side_m / 2.0 + airframe.mass_travel_m)
                         + airframe.gear_height_m + abs(airframe.body_cog_z_m) + abs(airframe.mass_plane_z_m)),
        cog_shift_per_m=k,
        cog_z_m=cz,
        inertia0_xx=airframe.body_inertia_xx_kg_m2 + own + spread + szz,
        inertia0_yy=airframe.body_inertia_yy_kg_m2 + own + spread + szz,
        inertia0_zz=airframe.body_inertia_zz_kg_m2 + own + 2.0 * spread,
        inertia_per_m2=2.0 * m - m_total * k * k,
        product_per_m2=m_total * k * k,
        cross_per_m=m_total * k * cz - 2.0 * m * zm,
    )


#: Driven coordinates at one instant:
#: (chi, chi_dot, chi_ddot, ups, ups_dot, ups_ddot, omega1, omega1_dot, omega2, omega2_dot).
Kinematics = tuple

#: Quantities that depend on the driven coordinates only (see :func:`mass_terms`).
MassTerms = tuple


def mass_terms(p: DynamicsParams, kin: Sequence, ops=SCALAR_OPS) -> MassTerms:
    """CoG offset, inverse inertia about the CoG, relative momentum, thrust, yaw torque.

    Parameters
    ----------
    p : DynamicsParams
    kin : Kinematics
        Driven coordinates at the instant.

    Returns
    -------
    tuple
        ``(cx, cy, cz, cdx, cdy, i00, i11, i22, i01, i02, i12, hx, hy, hz, thrust_n,
        yaw_torque_n_m)``: CoG position and velocity in the body frame (cdz = 0),
        the symmetric inverse of J_c, h_rel (body frame), total thrust and the rotors'
        reaction torque about body z.
    """
    chi, chid, _, ups, upsd, _, om1, _, om2, _ = kin
    # With k = 2m/M the CoG is c = (k chi, k ups, cz). Masses 1, 3 at (chi, +-l/2, zm) and 2, 4 at
    # (+-l/2, ups, zm) about the centre, shifted to the CoG (M (|c|^2 E - c c^T)), give the
    # inertia entries below; the constant parts are folded into DynamicsParams (docs/model.md).
    k, kq, kd, kz = p.cog_shift_per_m, p.inertia_per_m2, p.product_per_m2, p.cross_per_m
    c2, u2 = chi * chi, ups * ups
    a = p.inertia0_xx + kq * u2
    b = p.inertia0_yy + kq * c2
    c = p.inertia0_zz + kq * (c2 + u2)
    d = kd * chi * ups
    e = kz * chi
    f = kz * ups
    a11 = b * c - f * f
    a12 = e * f - c * d
    a13 = d * f - b * e
    inv_det = 1.0 / (a * a11 + d * a12 + e * a13)
    o1, o2 = om1 * om1, om2 * om2
    return (
        k * chi, k * ups, p.cog_z_m, k * chid, k * upsd,
        a11 * inv_det, (a * c - e * e) * inv_det, (a * b - d * d) * inv_det,
        a12 * inv_det, a13 * inv_det, (d * e - a * f) * inv_det,
        # Relative angular momentum about the CoG: sum m r x r' - M c x c' + rotor spin.
        kz * upsd, -kz * chid, kd * (ups * chid - chi * upsd) + p.rotor_inertia * (om1 - om2),
        p.thrust_coeff * (o1 + o2),
        p.drag_torque_coeff * (o2 - o1),
    )


def derivatives(p: DynamicsParams, y: Sequence, mt: MassTerms, wind: Sequence, ops=SCALAR_OPS,
                want_forces: bool = False, k: Sequence | None = None, s: float = 0.0):
    """Time derivative of the 13-element state.

    Parameters
    ----------
    p : DynamicsParams
    y : sequence
        ``(pN, pE, pD, vN, vE, vD, qw, qx, qy, qz, HN, HE, HD)``: CoG position and
        velocity (NED), attitude, angular momentum about the CoG (NED).
    mt : MassTerms
        :func:`mass_terms` at the same instant.
    wind : sequence
        Air velocity (NED, m/s).
    want_forces : bool
        Also return ``(omega_frd, force_nongrav_frd, torque_frd, h_body)``, for outputs.
    k, s : sequence and float, optional
        Evaluate at the state ``y + s k`` instead (the integrator's stages).

    Returns
    -------
    list
        dy/dt (and the extras when asked).
    """
    if k is None:
        _, _, pd, vn, ve, vd, qw, qx, qy, qz, hn, he, hd = y
    else:
        _, _, y2, y3, y4, y5, y6, y7, y8, y9, y10, y11, y12 = y
        _, _, k2, k3, k4, k5, k6, k7, k8, k9, k10, k11, k12 = k
        pd, vn, ve, vd = y2 + s * k2, y3 + s * k3, y4 + s * k4, y5 + s * k5
        qw, qx, qy, qz = y6 + s * k6, y7 + s * k7, y8 + s * k8, y9 + s * k9
        hn, he, hd = y10 + s * k10, y11 + s * k11, y12 + s * k12
    cx, cy, cz, cdx, cdy, i00, i11, i22, i01, i02, i12, hrx, hry, hrz, thrust, tau_yaw = mt
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = rotation_matrix(qw, qx, qy, qz)
    # Angular momentum in the body frame, then the body rate.
    hbx = r00 * hn + r10 * he + r20 * hd - hrx
    hby = r01 * hn + r11 * he + r21 * hd - hry
    hbz = r02 * hn + r12 * he + r22 * hd - hrz
    wx = i00 * hbx + i01 * hby + i02 * hbz
    wy = i01 * hbx + i11 * hby + i12 * hbz
    wz = i02 * hbx + i12 * hby + i22 * hbz
    # Air-relative velocity of the frame centre, body frame: R^T (v_c - wind) - omega x c - c'.
    an, ae, ad = vn - wind[0], ve - wind[1], vd - wind[2]
    ux = r00 * an + r10 * ae + r20 * ad - (wy * cz - wz * cy) - cdx
    uy = r01 * an + r11 * ae + r21 * ad - (wz * cx - wx * cz) - cdy
    uz = r02 * an + r12 * ae + r22 * ad - (wx * cy - wy * cx)
    # Thrust (tilted about body x by Cond 3) and quadratic drag, both acting at the frame centre.
    fx = -p.drag_x * ux * abs(ux)
    fy = thrust * p.tilt_sin - p.drag_y * uy * abs(uy)
    fz = -thrust * p.tilt_cos - p.drag_z * uz * abs(uz)
    # Torque about the CoG: (centre - c) x F + rotor reaction.
    tx = -(cy * fz - cz * fy)
    ty = -(cz * fx - cx * fz)
    tz = -(cx * fy - cy * fx) + tau_yaw
    fn = r00 * fx + r01 * fy + r02 * fz
    fe = r10 * fx + r11 * fy + r12 * fz
    fdn = r20 * fx + r21 * fy + r22 * fz
    tn = r00 * tx + r01 * ty + r02 * tz
    te = r10 * tx + r11 * ty + r12 * tz
    td = r20 * tx + r21 * ty + r22 * tz
    # Ground contact at the four feet, only when a foot can reach the ground.
    fn, fe, fdn, tn, te, td = ops.cond(
        ops.any(pd + p.contact_reach_m > 0.0), _with_ground, _without_ground,
        (p, pd, vn, ve, vd, (r00, r01, r02, r10, r11, r12, r20, r21, r22), wx, wy, wz, cx, cy, cz, cdx, cdy, ops,
         (fn, fe, fdn, tn, te, td)))
    inv_m = 1.0 / p.total_mass_kg
    dy = [
        vn, ve, vd,
        fn * inv_m, fe * inv_m, fdn * inv_m + p.gravity,
        -0.5 * (qx * wx + qy * wy + qz * wz),
        0.5 * (qw * wx + qy * wz - qz * wy),
        0.5 * (qw * wy + qz * wx - qx * wz),
        0.5 * (qw * wz + qx * wy - qy * wx),
        tn, te, td,
    ]
    if not want_forces:
        return dy
    # Non-gravitational force and torque about the CoG in the body frame (ground included).
    nfx = r00 * fn + r10 * fe + r20 * fdn
    nfy = r01 * fn + r11 * fe + r21 * fdn
    nfz = r02 * fn + r12 * fe + r22 * fdn
    btx = r00 * tn + r10 * te + r20 * td
    bty = r01 * tn + r11 * te + r21 * td
    btz = r02 * tn + r12 * te + r22 * td
    return dy, (wx, wy, wz), (nfx, nfy, nfz), (btx, bty, btz), (hbx + hrx, hby + hry, hbz + hrz)


def _without_ground(*args):
    """The wrench (last argument) unchanged: no foot can reach the ground."""
    return args[-1]


def _with_ground(p, pd, vn, ve, vd, r, wx, wy, wz, cx, cy, cz, cdx, cdy, ops, wrench):
    """``wrench`` (force and torque about the CoG, NED) plus that of the ground on the feet."""
    fn, fe, fd, gtn, gte, gtd = _ground(p, pd, vn, ve, vd, r, wx, wy, wz, cx, cy, cz, cdx, cdy, ops)
    return (wrench[0] + fn, wrench[1] + fe, wrench[2] + fd, wrench[3] + gtn, wrench[4] + gte, wrench[5] + gtd)


def _ground(p, pd, vn, ve, vd, r, wx, wy, wz, cx, cy, cz, cdx, cdy, ops):
    """Force and torque about the CoG (NED) of the four compliant feet on flat ground (D = 0)."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = r
    fn = fe = fd = tn = te = td = 0.0
    h = p.half_side_m
    for sx, sy in ((1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)):
        # Foot relative to the CoG, body frame, and its velocity relative to the CoG.
        bx, by, bz = sx * h - cx, sy * h - cy, p.gear_height_m - cz
        rvx = wy * bz - wz * by - cdx
        rvy = wz * bx - wx * bz - cdy
        rvz = wx * by - wy * bx
        dn = r00 * bx + r01 * by + r02 * bz
        de = r10 * bx + r11 * by + r12 * bz
        dd = r20 * bx + r21 * by + r22 * bz
        depth = pd + dd
        van = vn + r00 * rvx + r01 * rvy + r02 * rvz
        vae = ve + r10 * rvx + r11 * rvy + r12 * rvz
        vad = vd + r20 * rvx + r21 * rvy + r22 * rvz
        touching = depth > 0.0
        normal = ops.where(touching, ops.relu(p.ground_stiffness_n_m * depth + p.ground_damping_n_s_m * vad), 0.0)
        # Viscous friction saturated at the Coulomb limit.
        tan_n = -p.ground_friction_damping_n_s_m * van
        tan_e = -p.ground_friction_damping_n_s_m * vae
        mag = ops.sqrt(tan_n * tan_n + tan_e * tan_e) + 1e-12
        scale = ops.minimum(1.0, p.ground_friction * normal / mag)
        gn, ge, gd = tan_n * scale, tan_e * scale, -normal
        fn, fe, fd = fn + gn, fe + ge, fd + gd
        tn = tn + de * gd - dd * ge
        te = te + dd * gn - dn * gd
        td = td + dn * ge - de * gn
    return fn, fe, fd, tn, te, td


def rk4_step(p: DynamicsParams, y: Sequence, h: float, kin_start: Kinematics, kin_mid: Kinematics,
             kin_end: Kinematics, wind: Sequence, ops=SCALAR_OPS) -> list:
    """Advance the state by one fixed RK4 step and renormalise the quaternion.

    Parameters
    ----------
    p : DynamicsParams
    y : sequence
        State at the start of the step (see :func:`derivatives`).
    h : float
        Step (s).
    kin_start, kin_mid, kin_end : Kinematics
        The driven coordinates at the start, middle and end of the step.
    wind : sequence
        Air velocity held over the step (NED, m/s).

    Returns
    -------
    list
        The state at the end of the step.
    """
    return rk4_step_terms(p, y, h, mass_terms(p, kin_start, ops), mass_terms(p, kin_mid, ops),
                          mass_terms(p, kin_end, ops), wind, ops)


def rk4_step_terms(p: DynamicsParams, y: Sequence, h: float, mt_start: MassTerms, mt_mid: MassTerms,
                   mt_end: MassTerms, wind: Sequence, ops=SCALAR_OPS) -> list:
    """:func:`rk4_step` with the mass terms of the three stage instants already computed."""
    h2 = 0.5 * h
    k1 = derivatives(p, y, mt_start, wind, ops)
    k2 = derivatives(p, y, mt_mid, wind, ops, k=k1, s=h2)
    k3 = derivatives(p, y, mt_mid, wind, ops, k=k2, s=h2)
    k4 = derivatives(p, y, mt_end, wind, ops, k=k3, s=h)
    h6 = h / 6.0
    out = [a + h6 * (b1 + 2.0 * (b2 + b3) + b4) for a, b1, b2, b3, b4 in zip(y, k1, k2, k3, k4)]
    out[6], out[7], out[8], out[9] = normalised(out[6:10], ops)
    return out


def angular_acceleration(p: DynamicsParams, kin: Sequence, mt: MassTerms, omega: Sequence,
                         torque_body: Sequence, h_body: Sequence) -> tuple[float, float, float]:
    """Body angular acceleration, from d/dt of omega = J_c^-1 (H_b - h_rel).

    ``J_c omega' = tau - omega x H - J_c' omega - h_rel'``, all in the body frame; used for
    the IMU's specific force (it needs the mass accelerations, which the state does not).
    """
    chi, chid, chidd, ups, upsd, upsdd, _, om1d, _, om2d = kin
    cx, cy, cz, cdx, cdy, i00, i11, i22, i01, i02, i12 = mt[:11]
    m, mtot, zm = p.moving_mass_kg, p.total_mass_kg, p.mass_plane_z_m
    wx, wy, wz = omega
    hx, hy, hz = h_body
    cddx = 2.0 * m * chidd / mtot
    cddy = 2.0 * m * upsdd / mtot
    # dJ_c/dt from the second moments and the CoG shift.
    dsxx = 4.0 * m * chi * chid
    dsyy = 4.0 * m * ups * upsd
    cdot_c = cx * cdx + cy * cdy
    ja = dsyy - mtot * 2.0 * cy * cdy
    jb = dsxx - mtot * 2.0 * cx * cdx
    jc = dsxx + dsyy - mtot * 2.0 * cdot_c
    jd = mtot * (cdx * cy + cx * cdy)
    je = -2.0 * m * chid * zm + mtot * cdx * cz
    jf = -2.0 * m * upsd * zm + mtot * cdy * cz
    jw_x = ja * wx + jd * wy + je * wz
    jw_y = jd * wx + jb * wy + jf * wz
    jw_z = je * wx + jf * wy + jc * wz
    # dh_rel/dt: sum m r x r'' - M c x c'' + rotor spin-up.
    dhx = -2.0 * m * zm * upsdd + mtot * cz * cddy
    dhy = 2.0 * m * zm * chidd - mtot * cz * cddx
    dhz = -mtot * (cx * cddy - cy * cddx) + p.rotor_inertia * (om1d - om2d)
    rx = torque_body[0] - (wy * hz - wz * hy) - jw_x - dhx
    ry = torque_body[1] - (wz * hx - wx * hz) - jw_y - dhy
    rz = torque_body[2] - (wx * hy - wy * hx) - jw_z - dhz
    return (
        i00 * rx + i01 * ry + i02 * rz,
        i01 * rx + i11 * ry + i12 * rz,
        i02 * rx + i12 * ry + i22 * rz,
    )
