"""The tracking law's numerical step, one pure function, interpreted or compiled.

:func:`control_step` is the whole per-step arithmetic of
:meth:`firmware_py.control.controller.Controller.update`: the input check, the
feed-forward (drag, flatness, lag compensation), the errors, the nested roll/pitch rows,
the low-pass, the thrust and yaw rows, the thrust clamp, the allocation
(:func:`~firmware_py.control.allocation.allocate_wrench`) and the anti-windup integrals.
It is scalar Python in the subset :mod:`firmware_py.codegen` traces: the configuration (gains,
limits, physical constants and the on/off switches) is an input, so one generated C
function covers every design. ``python -m firmware_py.codegen`` writes
``firmware_py/control/_native.c``, which the package build compiles into the extension
``firmware_py.control._native``; without a C compiler, with a stale build, or with
``MMC_NATIVE=0``, :func:`step` is the interpreted :func:`step_python`. Both give
bit-identical results (a test flies the same flight both ways).

Both forms of :func:`step` work on flat buffers of doubles, as the plant kernel does:

* ``consts``: :class:`~firmware_py.control.allocation.AllocationConstants` then
  :class:`LawConstants` (:func:`pack_consts`);
* ``state``: :class:`LawState`, updated in place;
* the inputs: the step and the estimate's and reference's fields, numbers or tuples of
  numbers, flattened in order (:data:`INPUT_FIELDS`).
"""

from __future__ import annotations

import logging
from array import array
from pathlib import Path
from typing import NamedTuple

from firmware_py.codegen import FLOAT_OPS
from firmware_py.codegen import bindings as b
from firmware_py.codegen.rotation import rotation_matrix
from firmware_py.navigation.flatness import flat_state

from .allocation import INVALID_INPUT, NO_COLLECTIVE, AllocationConstants, allocate_wrench, safe_speed

__all__ = [
    "EXTENSION", "INPUT_FIELDS", "LawConstants", "LawState", "N_CONSTS", "N_INPUTS", "N_RESULTS", "N_STATE", "NATIVE",
    "RESULT_FIELDS", "control_step", "generate_c", "initial_state", "pack_consts", "step", "step_python",
]

log = logging.getLogger(__name__)


class LawConstants(NamedTuple):
    """The per-design constants of the tracking law (after the allocation's constants in ``consts``).

    The roll and pitch rows are in nested form (``Controller._nested``): ``c01 = k0 / k1``,
    ``c1 = k1 / k2``, ``c5 = k5 / k2``, ``c23 = k2 / k3``, then ``k3`` and ``k4``.
    Switches are 1.0 (on) or 0.0 (off).
    """

    mass_kg: float
    gravity_m_s2: float
    mass_ratio: float
    jxx_kg_m2: float
    jyy_kg_m2: float
    jzz_kg_m2: float
    thrust_coeff_n_s2: float
    drag_coeff_n_m_s2: float
    servo_tau_s: float
    rotor_tau_s: float
    drag_fwd_per_m: float  #: nominal body drag coefficients divided by the mass (1/m)
    drag_right_per_m: float
    drag_down_per_m: float
    roll_c01: float
    roll_c1: float
    roll_c5: float
    roll_c23: float
    roll_k3: float
    roll_k4: float
    pitch_c01: float
    pitch_c1: float
    pitch_c5: float
    pitch_c23: float
    pitch_k3: float
    pitch_k4: float
    vel_max_m_s: float  #: nested saturations of the tilt channels
    tilt_max_rad: float
    rate_max_rad_s: float
    torque_fb_max_n_m: float
    thr_k_pos: float  #: thrust row: down, v_down, thrust, integral
    thr_k_vel: float
    thr_k_thrust: float
    thr_k_int: float
    yaw_k_att: float  #: yaw row: yaw, rate, torque, integral
    yaw_k_rate: float
    yaw_k_torque: float
    yaw_k_int: float
    thrust_cmd_min_n: float
    thrust_cmd_max_n: float
    err_xy_max_m: float
    err_z_max_m: float
    err_v_max_m_s: float
    lpf_tau_s: float  #: time constant of the roll/pitch feedback low-pass (0: off)
    int_lim_xy_m_s: float
    int_lim_z_m_s: float
    int_lim_yaw_rad_s: float
    ff_on: float  #: flatness feed-forward
    drag_ff_on: float  #: drag in the feed-forward (only with ff_on)
    lag_on: float  #: servo and rotor lag compensation
    int_on: float  #: integral action


class LawState(NamedTuple):
    """What the law carries from one step to the next."""

    i_fwd_m_s: float
    i_right_m_s: float
    i_down_m_s: float
    i_yaw_rad_s: float
    prev_tau_x_n_m: float  #: the previous feed-forward torques (for the lag compensation)
    prev_tau_y_n_m: float
    prev_tau_z_n_m: float
    has_prev_tau: float  #: 1.0 once the previous torques exist
    fb_x_n_m: float  #: the low-passed roll/pitch feedback torques
    fb_y_n_m: float
    has_fb: float  #: 1.0 once the low-pass has a value
    last_sum_sq: float  #: the allocator's last valid collective (rad^2/s^2), NO_COLLECTIVE if none


#: The results of one step, after the new state.
RESULT_FIELDS = (
    "omega1_rad_s", "omega2_rad_s", "chi_m", "ups_m", "flags", "thrust_cmd_n", "tau_x_cmd_n_m",
    "tau_y_cmd_n_m", "tau_z_cmd_n_m", "e_fwd_m", "e_right_m", "e_down_m", "rejected",
)

#: The inputs of one step, flattened.
INPUT_FIELDS = (
    "dt_s", "px", "py", "pz", "vx", "vy", "vz", "qw", "qx", "qy", "qz", "wx", "wy", "wz", "chi", "ups", "om1", "om2",
    "rpx", "rpy", "rpz", "rvx", "rvy", "rvz", "rax", "ray", "raz", "rjx", "rjy", "rjz", "rsx", "rsy", "rsz",
    "ryaw", "ryaw_rate", "ryaw_acc",
)

_N_ALLOC = len(AllocationConstants._fields)
N_CONSTS = _N_ALLOC + len(LawConstants._fields)
N_STATE = len(LawState._fields)
N_INPUTS = len(INPUT_FIELDS)
N_RESULTS = len(RESULT_FIELDS)


INITIAL_STATE = array("d", LawState(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, NO_COLLECTIVE))
"""The reset state (see :func:`initial_state`); copy it, never write to it."""


def initial_state() -> array:
    """A reset ``state`` buffer: zero integrals, no history, no collective yet."""
    return array("d", INITIAL_STATE)


def pack_consts(alloc: AllocationConstants, law: LawConstants) -> array:
    """The ``consts`` buffer of a design."""
    return array("d", (*alloc, *law))


def _clamp(x, lim, ops):
    return ops.where(x > lim, lim, ops.where(x < -lim, -lim, x))


def _nested_tilt_channel(c01, c1, c5, c23, k3, k4, c: LawConstants, e_pos, e_vel, integral, e_att, e_rate,
                         e_torque, ops):
    """One horizontal channel (roll or pitch) of the nested LQR law; returns (torque, saturated).

    The velocity, tilt, rate and torque commands are clamped in turn (``c``'s limits); the
    channel counts as saturated (its integral freezes) when the tilt or the torque clamp is
    active.
    """
    tilt_lim, trq_lim = c.tilt_max_rad, c.torque_fb_max_n_m
    v_c = _clamp(-c01 * e_pos, c.vel_max_m_s, ops)
    a_c = -c1 * (e_vel - v_c) - c5 * integral
    saturated = (a_c > tilt_lim) | (a_c < -tilt_lim)
    a_c = _clamp(a_c, tilt_lim, ops)
    w_c = _clamp(-c23 * (e_att - a_c), c.rate_max_rad_s, ops)
    torque = -k3 * (e_rate - w_c) - k4 * e_torque
    over = (torque > trq_lim) | (torque < -trq_lim)
    torque = ops.where(over, ops.where(torque > 0.0, trq_lim, -trq_lim), torque)
    return torque, saturated | over


def _reference_derivatives(c: LawConstants, rv, ra, rj, rs, ryaw, ops):
    """Acceleration, jerk and snap of the reference as they are (no drag feed-forward)."""
    return (*ra, *rj, *rs)


def _drag_feed_forward(c: LawConstants, rv, ra, rj, rs, ryaw, ops):
    """Acceleration, jerk and snap with the nominal quadratic body drag (still air) added.

    The thrust must also cancel ``F_d = -D v|v|``, i.e. fly ``a = a_ref + D v|v| / M`` (and its
    derivatives), the drag taken in the reference's heading frame (small tilt).
    """
    (rvx, rvy, rvz), (rax, ray, raz), (rjx, rjy, rjz), (rsx, rsy, rsz) = rv, ra, rj, rs
    cy, sy = ops.cos(ryaw), ops.sin(ryaw)
    dxm, dym, dzm = c.drag_fwd_per_m, c.drag_right_per_m, c.drag_down_per_m
    dxm2, dym2, dzm2 = 2.0 * dxm, 2.0 * dym, 2.0 * dzm  # the factor of the drag's derivatives
    vf, vr = cy * rvx + sy * rvy, cy * rvy - sy * rvx
    af_, ar_ = cy * rax + sy * ray, cy * ray - sy * rax
    jf_, jr_ = cy * rjx + sy * rjy, cy * rjy - sy * rjx
    avf, avr, avz = abs(vf), abs(vr), abs(rvz)
    df0, dr0, dz0 = dxm * vf * avf, dym * vr * avr, dzm * rvz * avz
    df1, dr1, dz1 = dxm2 * avf * af_, dym2 * avr * ar_, dzm2 * avz * raz
    df2 = dxm2 * (ops.where(vf >= 0.0, af_ * af_, -af_ * af_) + avf * jf_)
    dr2 = dym2 * (ops.where(vr >= 0.0, ar_ * ar_, -ar_ * ar_) + avr * jr_)
    dz2 = dzm2 * (ops.where(rvz >= 0.0, raz * raz, -raz * raz) + avz * rjz)
    return (rax + cy * df0 - sy * dr0, ray + sy * df0 + cy * dr0, raz + dz0,
            rjx + cy * df1 - sy * dr1, rjy + sy * df1 + cy * dr1, rjz + dz1,
            rsx + cy * df2 - sy * dr2, rsy + sy * df2 + cy * dr2, rsz + dz2)


def _integrate(integral, error, dt, lim, frozen, ops):
    """One clamped error integral, held while ``frozen``."""
    return ops.where(frozen, integral, _clamp(integral + error * dt, lim, ops))


def control_step(a: AllocationConstants, c: LawConstants, s: LawState, x, ops=FLOAT_OPS) -> tuple:
    """One step of the tracking law (see :mod:`firmware_py.control.controller` for the equations).

    Parameters
    ----------
    a : AllocationConstants
    c : LawConstants
    s : LawState
    x : sequence of float
        The inputs, :data:`INPUT_FIELDS`.
    ops : namespace, optional
        :data:`firmware_py.codegen.FLOAT_OPS` or :data:`firmware_py.codegen.TRACE_OPS`.

    Returns
    -------
    tuple
        The new :class:`LawState` followed by :data:`RESULT_FIELDS`. A non-finite input
        (other than the step) gives the allocator's safe output, the ``INVALID_INPUT`` flag,
        ``rejected = 1`` and the state unchanged; a step outside (0, 1) s stops the integrals
        and the lag differences.
    """
    check = x[1]
    for v in x[2:]:
        check = check + v
    diff = check - check  # 0 unless NaN or inf somewhere
    return ops.cond((diff >= 0.0) & (diff <= 0.0), _valid_step, _rejected_step, (a, c, s, x, ops))


def _rejected_step(a: AllocationConstants, c: LawConstants, s: LawState, x, ops) -> tuple:
    speed = safe_speed(a, s.last_sum_sq, ops)
    return (*s, speed, speed, 0.0, 0.0, float(INVALID_INPUT), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)


def _valid_step(a: AllocationConstants, c: LawConstants, s: LawState, x, ops) -> tuple:
    (dt_s, px, py, pz, vx, vy, vz, qw, qx, qy, qz, wx, wy, wz, chi_m, ups_m, om1, om2,
     rpx, rpy, rpz, rvx, rvy, rvz, rax, ray, raz, rjx, rjy, rjz, rsx, rsy, rsz, ryaw, ryaw_rate, ryaw_acc) = x
    dt = ops.where((dt_s > 0.0) & (dt_s < 1.0), dt_s, 0.0)
    stepping = dt > 0.0
    mass, g = c.mass_kg, c.gravity_m_s2
    jxx, jyy, jzz = c.jxx_kg_m2, c.jyy_kg_m2, c.jzz_kg_m2

    # 1. Feed-forward (flatness), with the drag.
    fa_fj_fs = ops.cond(c.drag_ff_on > 0.5, _drag_feed_forward, _reference_derivatives,
                        (c, (rvx, rvy, rvz), (rax, ray, raz), (rjx, rjy, rjz), (rsx, rsy, rsz), ryaw, ops))
    (n, n_dot, d00, d01, d02, d10, d11, d12, d20, d21, d22, rwx, rwy, rwz, awx, awy, awz) = ops.cond(
        c.ff_on > 0.5, _flat_feed_forward, _level_feed_forward, (c, fa_fj_fs, ryaw, ryaw_rate, ryaw_acc, ops))
    thr_ff = mass * n
    tx_ff = jxx * awx + (jzz - jyy) * rwy * rwz
    ty_ff = jyy * awy + (jxx - jzz) * rwz * rwx
    tz_ff = jzz * awz + (jyy - jxx) * rwx * rwy
    thr_cmd, tx_cmd, ty_cmd, tz_cmd = ops.cond(c.lag_on > 0.5, _lag_compensated, _uncompensated,
                                               (c, s, thr_ff, tx_ff, ty_ff, tz_ff, n_dot, dt, stepping, ops))

    # 2. Errors.
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = rotation_matrix(qw, qx, qy, qz)
    hn = ops.sqrt(r00 * r00 + r10 * r10)
    ch, sh = ops.cond(hn > 1e-6, _heading_of_body, _heading_of_reference, (r00, r10, hn, ryaw, ops))
    ex, ey, ez_raw = px - rpx, py - rpy, pz - rpz
    e_fwd_raw = ch * ex + sh * ey
    e_right_raw = ch * ey - sh * ex
    e_fwd, e_right = _clip_norm(e_fwd_raw, e_right_raw, c.err_xy_max_m, ops)
    ez = _clamp(ez_raw, c.err_z_max_m, ops)
    evx, evy, evz = vx - rvx, vy - rvy, vz - rvz
    ev_fwd, ev_right = _clip_norm(ch * evx + sh * evy, ch * evy - sh * evx, c.err_v_max_m_s, ops)
    evz = _clamp(evz, c.err_v_max_m_s, ops)
    # E = R_d^T R; e_R = vee(E - E^T) / 2; e_w = w - E^T w_d.
    e00 = d00 * r00 + d10 * r10 + d20 * r20
    e01 = d00 * r01 + d10 * r11 + d20 * r21
    e02 = d00 * r02 + d10 * r12 + d20 * r22
    e10 = d01 * r00 + d11 * r10 + d21 * r20
    e11 = d01 * r01 + d11 * r11 + d21 * r21
    e12 = d01 * r02 + d11 * r12 + d21 * r22
    e20 = d02 * r00 + d12 * r10 + d22 * r20
    e21 = d02 * r01 + d12 * r11 + d22 * r21
    e22 = d02 * r02 + d12 * r12 + d22 * r22
    er_x = 0.5 * (e21 - e12)
    er_y = 0.5 * (e02 - e20)
    er_z = 0.5 * (e10 - e01)
    ew_x = wx - (e00 * rwx + e10 * rwy + e20 * rwz)
    ew_y = wy - (e01 * rwx + e11 * rwy + e21 * rwz)
    ew_z = wz - (e02 * rwx + e12 * rwy + e22 * rwz)
    o1s, o2s = om1 * om1, om2 * om2
    thr_est = c.thrust_coeff_n_s2 * (o1s + o2s)
    k2 = 2.0 * c.mass_ratio * thr_est
    et_x = k2 * ups_m - tx_ff
    et_y = -k2 * chi_m - ty_ff
    et_z = c.drag_coeff_n_m_s2 * (o2s - o1s) - tz_ff
    et_t = thr_est - thr_ff

    # 3. Feedback: the nested roll/pitch rows (sat_x / sat_y: a saturation inside the channel).
    i_fwd, i_right, i_down, i_yaw = s.i_fwd_m_s, s.i_right_m_s, s.i_down_m_s, s.i_yaw_rad_s
    fb_x, sat_x = _nested_tilt_channel(c.roll_c01, c.roll_c1, c.roll_c5, c.roll_c23, c.roll_k3, c.roll_k4, c,
                                       e_right, ev_right, i_right, er_x, ew_x, et_x, ops)
    fb_y, sat_y = _nested_tilt_channel(c.pitch_c01, c.pitch_c1, c.pitch_c5, c.pitch_c23, c.pitch_k3, c.pitch_k4, c,
                                       e_fwd, ev_fwd, i_fwd, er_y, ew_y, et_y, ops)
    # The filtered torques, then the filter's new state (unchanged while it is off).
    fb_x, fb_y, new_fb_x, new_fb_y, has_fb = ops.cond(c.lpf_tau_s > 0.0, _low_pass, _no_low_pass,
                                                      (c, s, fb_x, fb_y, dt, stepping, ops))
    tx_cmd = tx_cmd + fb_x
    ty_cmd = ty_cmd + fb_y
    # The vertical integral mostly cancels a thrust-scale error (mass, efficiency, tilt), so it
    # scales with the specific thrust the reference needs (n / g = 1 at hover).
    thr_cmd = thr_cmd - (c.thr_k_pos * ez + c.thr_k_vel * evz + c.thr_k_thrust * et_t
                         + c.thr_k_int * i_down * (n / g))
    tz_cmd = tz_cmd - (c.yaw_k_att * er_z + c.yaw_k_rate * ew_z + c.yaw_k_torque * et_z + c.yaw_k_int * i_yaw)

    # 4. Allocation (collective kept where the masses keep their authority and yaw its headroom).
    lo, hi = c.thrust_cmd_min_n, c.thrust_cmd_max_n
    thr_under, thr_over = thr_cmd < lo, thr_cmd > hi
    thr_cmd = ops.where(thr_under, lo, ops.where(thr_over, hi, thr_cmd))
    o1, o2, chi, ups, last_sum_sq, thr_sat, yaw_sat, roll_sat, pitch_sat, flags = allocate_wrench(
        thr_cmd, tx_cmd, ty_cmd, tz_cmd, thr_est, a, s.last_sum_sq, ops, thrust_clipped=thr_under | thr_over)

    # 5. Integrals with anti-windup (frozen while the channel saturates).
    off = (c.int_on < 0.5) | (dt <= 0.0)
    i_right = _integrate(i_right, e_right, dt, c.int_lim_xy_m_s, off | sat_x | (roll_sat > 0.5), ops)
    i_fwd = _integrate(i_fwd, e_fwd, dt, c.int_lim_xy_m_s, off | sat_y | (pitch_sat > 0.5), ops)
    i_down = _integrate(i_down, ez, dt, c.int_lim_z_m_s, off | (thr_sat > 0.5), ops)
    i_yaw = _integrate(i_yaw, er_z, dt, c.int_lim_yaw_rad_s, off | (yaw_sat > 0.5), ops)
    return (i_fwd, i_right, i_down, i_yaw, tx_ff, ty_ff, tz_ff, 1.0, new_fb_x, new_fb_y, has_fb, last_sum_sq,
            o1, o2, chi, ups, flags, thr_cmd, tx_cmd, ty_cmd, tz_cmd, e_fwd_raw, e_right_raw, ez_raw, 0.0)


# Branches of the step (module-level functions given their inputs: ops.cond's calling convention).
def _flat_feed_forward(c: LawConstants, fa_fj_fs, ryaw, ryaw_rate, ryaw_acc, ops):
    return flat_state(*fa_fj_fs, ryaw, ryaw_rate, ryaw_acc, c.gravity_m_s2, ops)


def _level_feed_forward(c: LawConstants, fa_fj_fs, ryaw, ryaw_rate, ryaw_acc, ops):
    """Without feed-forward: hover thrust, level at the reference yaw, its yaw rate only."""
    cy, sy = ops.cos(ryaw), ops.sin(ryaw)
    return c.gravity_m_s2, 0.0, cy, -sy, 0.0, sy, cy, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, ryaw_rate, 0.0, 0.0, 0.0


def _lag_compensated(c: LawConstants, s: LawState, thr_ff, tx_ff, ty_ff, tz_ff, n_dot, dt, stepping, ops):
    """``x + tau x'``: the thrust's rate analytic, the torques' by a difference with the previous step."""
    return (thr_ff + c.rotor_tau_s * c.mass_kg * n_dot,
            *ops.cond((s.has_prev_tau > 0.5) & stepping, _torque_lag, _torque_ff, (c, s, tx_ff, ty_ff, tz_ff, dt)))


def _uncompensated(c: LawConstants, s: LawState, thr_ff, tx_ff, ty_ff, tz_ff, n_dot, dt, stepping, ops):
    return thr_ff, tx_ff, ty_ff, tz_ff


def _torque_lag(c: LawConstants, s: LawState, tx_ff, ty_ff, tz_ff, dt):
    ks, kr = c.servo_tau_s / dt, c.rotor_tau_s / dt
    return (tx_ff + ks * (tx_ff - s.prev_tau_x_n_m), ty_ff + ks * (ty_ff - s.prev_tau_y_n_m),
            tz_ff + kr * (tz_ff - s.prev_tau_z_n_m))


def _torque_ff(c: LawConstants, s: LawState, tx_ff, ty_ff, tz_ff, dt):
    return tx_ff, ty_ff, tz_ff


def _heading_of_body(r00, r10, hn, ryaw, ops):
    return r00 / hn, r10 / hn


def _heading_of_reference(r00, r10, hn, ryaw, ops):
    """Body x axis (nearly) vertical: the reference's heading."""
    return ops.cos(ryaw), ops.sin(ryaw)


def _low_pass(c: LawConstants, s: LawState, fb_x, fb_y, dt, stepping, ops):
    fx, fy = ops.cond((s.has_fb > 0.5) & stepping, _filtered, _unfiltered, (c, s, fb_x, fb_y, dt))
    return fx, fy, fx, fy, 1.0


def _no_low_pass(c: LawConstants, s: LawState, fb_x, fb_y, dt, stepping, ops):
    return fb_x, fb_y, s.fb_x_n_m, s.fb_y_n_m, s.has_fb


def _filtered(c: LawConstants, s: LawState, fb_x, fb_y, dt):
    w = dt / (c.lpf_tau_s + dt)
    fx, fy = s.fb_x_n_m, s.fb_y_n_m
    return fx + w * (fb_x - fx), fy + w * (fb_y - fy)


def _unfiltered(c: LawConstants, s: LawState, fb_x, fb_y, dt):
    return fb_x, fb_y


def _clip_norm(u, v, lim, ops):
    """``(u, v)`` scaled down to the length ``lim`` if longer."""
    norm = ops.sqrt(u * u + v * v)
    return ops.cond(norm > lim, _scaled, _unscaled, (u, v, lim, norm))


def _scaled(u, v, lim, norm):
    k = lim / norm
    return u * k, v * k


def _unscaled(u, v, lim, norm):
    return u, v


# ---------------------------------------------------------------------- flat-buffer forms
_A, _L, _S = _N_ALLOC, N_CONSTS, N_CONSTS + N_STATE


def _step_flat(v, ops):
    return control_step(AllocationConstants(*v[:_A]), LawConstants(*v[_A:_L]), LawState(*v[_L:_S]), v[_S:], ops)


def _flatten(inputs) -> list:
    x = []
    for item in inputs:
        if isinstance(item, (tuple, list)):
            x += item
        else:
            x.append(item)
    return x


def step_python(consts, state, *inputs) -> tuple:
    """Interpreted :func:`step`."""
    x = _flatten(inputs)
    if len(consts) != N_CONSTS or len(state) != N_STATE or len(x) != N_INPUTS:
        raise ValueError(f"step needs {N_CONSTS} consts, {N_STATE} state values and {N_INPUTS} inputs, "
                         f"got {len(consts)}, {len(state)} and {len(x)}")
    out = control_step(AllocationConstants(*consts[:_A]), LawConstants(*consts[_A:]), LawState(*state), x)
    state[:] = array("d", out[:N_STATE])
    return out[N_STATE:]


# ---------------------------------------------------------------------- the compiled extension
EXTENSION = b.Extension(
    module="firmware_py.control._native", source=Path(__file__).with_name("_native.c"), what="the control law",
    header="""Generated by `python -m firmware_py.codegen` from firmware_py/control/law.py,
firmware_py/control/allocation.py and firmware_py/navigation/flatness.py: do not edit.
Compile without floating-point contraction (-ffp-contract=off) so that the results are
bit-identical to the interpreted law.""",
    kernels=(b.Kernel("step", _step_flat, N_CONSTS + N_STATE + N_INPUTS),),
    functions=(b.Function(
        "step", "step(consts, state, *inputs) -> tuple\n\n"
        "One step of firmware_py.control.law.control_step: consts and state are buffers of doubles\n"
        "(state is updated in place), the inputs numbers or tuples of numbers; returns the results.",
        params=(b.Buffer("consts", N_CONSTS), b.Buffer("state", N_STATE, writable=True),
                b.Flattened("inputs", N_INPUTS)),
        calls=(b.Call("step", (b.Part("consts"), b.Part("state"), b.Part("inputs")),
                      stores=(("state", 0, b.Out("step", 0, N_STATE)),)),),
        result=b.Floats(b.Out("step", N_STATE, None))),),
)
"""The compiled extension: its traced function and its Python function (see :mod:`firmware_py.codegen.bindings`)."""

NATIVE = EXTENSION.load()
"""The compiled law, or None (then :func:`step` is interpreted)."""

step = NATIVE.step if NATIVE is not None else step_python
"""``step(consts, state, *inputs) -> tuple``: one :func:`control_step` on flat buffers.

``state`` (:class:`LawState`) is updated in place; each input is a number or a tuple (or
list) of numbers, together :data:`INPUT_FIELDS` in order; returns :data:`RESULT_FIELDS`."""


def generate_c() -> str:
    """The C source of ``firmware_py.control._native`` for the current law."""
    return EXTENSION.generate_c()
