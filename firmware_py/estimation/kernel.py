"""The estimator's numerical steps, pure functions interpreted or compiled.

:func:`imu_step` is the whole numerical part of one IMU frame of
:meth:`firmware_py.estimation.estimator.Estimator.update`: the attitude propagation with
the trapezoidal body rate, the lever-arm compensation, the rotation of the specific force
into NED, the output prediction, and the output's finiteness check and Euler angles
(:func:`output`, also run alone when measurements changed the state after the
prediction). The measurements' common paths are kernels too: :func:`pose_attitude` and
:func:`mag_heading` (attitude aiding), :func:`rotate` (the GNSS-aided and gravity
levelling), :func:`history_blend` (the attitude at a delayed instant),
:func:`delayed_step` (the delayed filter's stepping) and :func:`fuse_h_pos`,
:func:`fuse_h_vel`, :func:`fuse_v_pos`, :func:`fuse_v_vel`, :func:`fuse_baro` (the position
filter's fusions with their covariance updates); the estimator keeps validation, gating
decisions, resets, counters and logging. All are scalar Python in the subset
:mod:`firmware_py.codegen` traces, split by job: :mod:`.attitude_kernel` (the frame and the
attitude aiding), :mod:`.position_kernel` (the delayed filter and its fusions), on the
buffers of :mod:`.kernel_layout`; this module holds their interpreted entry points, the
extension's declaration and the names the estimator calls. ``python -m firmware_py.codegen`` writes
``firmware_py/estimation/_native.c``, which the package build compiles into the extension
``firmware_py.estimation._native``; without a C compiler, with a stale build, or with
``MMC_NATIVE=0``, the interpreted forms (``*_python``) run instead. Both give bit-identical
results, and the same results as the estimator's code before it was compiled (the same
operations in the same order).

The functions work on flat buffers of doubles:

* ``consts``: :data:`CONST_FIELDS` (:func:`pack_consts`);
* ``state``: :data:`STATE_FIELDS` (:func:`initial_state`), updated in place;
* then the numbers each function documents.

:func:`step` returns ``(an, ae, ad, output)``, the step's NED acceleration (for the delayed
filter) and the output ``(finite, position, velocity, quaternion, euler, rate, gyro_bias)``
(``finite`` a bool, the rest tuples), which :func:`output_step` also returns.
"""

from __future__ import annotations

import logging
from array import array
from pathlib import Path

from firmware_py.codegen import bindings as b

from .attitude_kernel import accel_bias, history_blend, imu_step, mag_heading, output, pose_attitude, rotate
from .kernel_layout import (ACC_LIMIT, ACC_PREV, BG, CONST_FIELDS, F_NED, GYRO_LIMIT, GYRO_PREV, N_CONSTS, N_FRAME,
                            N_STATE, OFFSET, RATE, STATE_FIELDS, XD, XO, B, Q, initial_state, pack_consts)
from .position_kernel import delayed_step, fuse_baro, fuse_h_pos, fuse_h_vel, fuse_v_pos, fuse_v_vel

__all__ = [
    "ACC_LIMIT", "ACC_PREV", "B", "BG", "CONST_FIELDS", "EXTENSION", "F_NED", "GYRO_LIMIT", "GYRO_PREV", "NATIVE",
    "N_CONSTS", "N_STATE", "OFFSET", "Q", "RATE", "STATE_FIELDS", "XD", "XO", "accel_bias", "accel_bias_step",
    "advance", "baro_step", "delayed_step", "fuse_baro", "fuse_h_pos", "fuse_h_vel", "fuse_v_pos", "fuse_v_vel", "generate_c",
    "h_pos_step", "h_vel_step", "history_attitude", "history_blend", "imu_sample", "imu_step", "initial_state",
    "mag_heading", "mag_step", "output", "output_step", "pack_consts", "pose_attitude", "pose_attitude_step",
    "pose_step", "rotate", "rotate_step", "step", "v_pos_step", "v_vel_step",
]

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------- interpreted forms
def _on_state(function, name: str):
    def interpreted(state, *c) -> tuple:
        _check(state)
        r = function(state, c)
        state[:] = array("d", r[:N_STATE])
        return r[N_STATE:]

    interpreted.__name__ = interpreted.__qualname__ = name
    interpreted.__doc__ = f"Interpreted kernel step: :func:`{function.__name__}` on a state buffer."
    return interpreted


h_pos_python = _on_state(fuse_h_pos, "h_pos_python")
h_vel_python = _on_state(fuse_h_vel, "h_vel_python")
v_pos_python = _on_state(fuse_v_pos, "v_pos_python")
v_vel_python = _on_state(fuse_v_vel, "v_vel_python")
baro_python = _on_state(fuse_baro, "baro_python")
mag_python = _on_state(mag_heading, "mag_python")


def advance_python(state, inputs, horizon: int, t_next: int | None, moved) -> int | None:
    """Interpreted :func:`advance`."""
    _check(state)
    last = None
    while inputs:
        t0, t1, dt, an, ae, ad, m = inputs[0]
        if t1 > horizon or (t_next is not None and t_next < t1):
            break
        adjust = m is not moved
        state[XD:XD + 6] = array("d", delayed_step(state, (dt, an, ae, ad, 1.0 if adjust else 0.0,
                                                           moved[0], m[0], moved[1], m[1])))
        inputs.popleft()
        last = t1
    return last


def imu_sample(accel, gyro) -> tuple | None:
    """``(ax, ay, az, gx, gy, gz)`` if both are three numbers inside the limits, else None."""
    try:
        ax, ay, az = accel
        gx, gy, gz = gyro
        ok = (-ACC_LIMIT < ax < ACC_LIMIT and -ACC_LIMIT < ay < ACC_LIMIT and -ACC_LIMIT < az < ACC_LIMIT
              and -GYRO_LIMIT < gx < GYRO_LIMIT and -GYRO_LIMIT < gy < GYRO_LIMIT and -GYRO_LIMIT < gz < GYRO_LIMIT)
    except (TypeError, ValueError):
        return None
    return (ax, ay, az, gx, gy, gz) if ok else None


def _check(state, consts=None) -> None:
    if len(state) != N_STATE or (consts is not None and len(consts) != N_CONSTS):
        raise ValueError(f"the kernel needs {N_STATE} state values and {N_CONSTS} consts")


def step_python(consts, state, dt, accel, gyro) -> tuple | None:
    """Interpreted :func:`step`."""
    _check(state, consts)
    sample = imu_sample(accel, gyro)
    if sample is None:
        return None
    r = imu_step(consts, state, (dt, *sample))
    state[:] = array("d", r[:N_STATE])
    an, ae, ad, finite, e0, e1, e2 = r[N_STATE:]
    return an, ae, ad, _packed(r, finite, e0, e1, e2)


def output_step_python(state) -> tuple:
    """Interpreted :func:`output_step`."""
    _check(state)
    finite, e0, e1, e2 = output(state)
    return _packed(state, finite, e0, e1, e2)


def _packed(s, finite, e0, e1, e2) -> tuple:
    return (finite != 0.0, (s[XO], s[XO + 2], s[XO + 4]), (s[XO + 1], s[XO + 3], s[XO + 5]),
            (s[Q], s[Q + 1], s[Q + 2], s[Q + 3]), (e0, e1, e2), (s[RATE], s[RATE + 1], s[RATE + 2]),
            (s[BG], s[BG + 1], s[BG + 2]))


def accel_bias_python(state) -> tuple:
    """Interpreted :func:`accel_bias_step`."""
    _check(state)
    return accel_bias(state)


def history_attitude_python(hist, t_us: int, corr: tuple) -> tuple | None:
    """Interpreted :func:`history_attitude`."""
    if not hist or t_us < hist[0][0]:
        return None
    i = len(hist) - 1
    while i > 0 and hist[i][0] > t_us:
        i -= 1
    t0, q0, c0 = hist[i]
    if t0 < t_us and i + 1 < len(hist):
        t1, q1, c1 = hist[i + 1]
        return history_blend((*q0, *c0, *q1, *c1, *corr, (t_us - t0) / (t1 - t0), 1.0, float(c1 is not c0),
                              float(c0 is not corr)))
    if c0 is corr:
        return q0
    return history_blend((*q0, *c0, *q0, *c0, *corr, 0.0, 0.0, 0.0, 1.0))


def pose_python(state, hist, t_m: int, aw, ax, ay, az, gate2, k, ki, corr: tuple, err2, dt) -> tuple | None:
    """Interpreted :func:`pose_step`."""
    q_then = history_attitude_python(hist, t_m, corr)
    if q_then is None:
        return None
    return pose_attitude_python(state, aw, ax, ay, az, *q_then, gate2, k, ki, *corr, err2, dt)


def rotate_python(state, *c) -> tuple:
    """Interpreted :func:`rotate_step`."""
    _check(state)
    r = rotate(state, c)
    state[:] = array("d", r[:N_STATE])
    return r[N_STATE:]


def pose_attitude_python(state, *c) -> tuple:
    """Interpreted :func:`pose_attitude_step`."""
    _check(state)
    r = pose_attitude(state, c)
    state[:] = array("d", r[:N_STATE])
    return r[N_STATE:]


# ---------------------------------------------------------------------- code generation
def _imu_flat(v, ops):
    return imu_step(v[:N_CONSTS], v[N_CONSTS:N_CONSTS + N_STATE], v[N_CONSTS + N_STATE:], ops)


def _on_flat(function):
    def flat(v, ops):
        return function(v[:N_STATE], v[N_STATE:], ops)

    return flat


# The numbers after the state of each state-updating function, by name (as its docstring lists them).
_U3 = tuple(f"u{i}" for i in range(6))
_U4 = tuple(f"u{i}" for i in range(10))
_CORR = ("cw", "cx", "cy", "cz")
_ON_STATE = {
    "rotate": ("rotate_step", ("rx", "ry", "rz", "ki", "ex", "ey", "ez", "with_bias", *_CORR),
               "the new correction product"),
    "pose_attitude": ("pose_attitude_step", ("aw", "ax", "ay", "az", "bw", "bx", "by", "bz", "gate2", "k", "ki", *_CORR,
                                             "err2", "dt"), "(cw, cx, cy, cz, applied, e2, err2)"),
    "fuse_h_pos": ("h_pos_step", (*_U3, "d", "q_acc", "q_bias", "zn", "ze", "sd", "tau", "an", "ae", "gate2",
                                  "initialised", "big_t"), "(u..., applied, yn, ye)"),
    "fuse_h_vel": ("h_vel_step", (*_U3, "zn", "ze", "r", "tau", "an", "ae", "gate2", "big_t"),
                   "(u..., applied, yn, ye)"),
    "fuse_v_pos": ("v_pos_step", (*_U4, "d", "q_acc", "q_bias", "q_offset", "zd", "sd", "tau", "ad", "gate2",
                                  "initialised", "big_t"), "(u..., applied, y)"),
    "fuse_v_vel": ("v_vel_step", (*_U4, "zd", "r", "tau", "ad", "gate2", "big_t"), "(u..., applied, y)"),
    "fuse_baro": ("baro_step", (*_U4, "d", "q_acc", "q_bias", "q_offset", "alt", "home_alt", "r", "tau", "ad", "gate2",
                                "offset_set", "big_t"), "(u..., applied, y)"),
    "mag_heading": ("mag_step", ("mx", "my", "mz", "decl", "gate", "has_last", "dt", "tau", "ki", *_CORR),
                    "(cw, cx, cy, cz, status, err)"),
}
_TRACED = {"rotate": rotate, "pose_attitude": pose_attitude, "fuse_h_pos": fuse_h_pos, "fuse_h_vel": fuse_h_vel,
           "fuse_v_pos": fuse_v_pos, "fuse_v_vel": fuse_v_vel, "fuse_baro": fuse_baro, "mag_heading": mag_heading}


def _on_state_function(kernel: str) -> b.Function:
    """``NAME(state, *numbers) -> results``: the kernel on the state (updated in place) and the numbers."""
    name, numbers, returns = _ON_STATE[kernel]
    return b.Function(
        name, f"{name}(state, {', '.join(numbers)})\n-> {returns}\n\n"
        f"firmware_py.estimation.kernel.{kernel}: state updated in place.",
        params=(b.Buffer("state", N_STATE, writable=True), *(b.Number(n) for n in numbers)),
        calls=(b.Call(kernel, (b.Part("state"), *(b.Part(n) for n in numbers)),
                      stores=(("state", 0, b.Out(kernel, 0, N_STATE)),)),),
        result=b.Floats(b.Out(kernel, N_STATE, None)))


def _packed_output(state, out, at: int) -> b.Pack:
    """``(finite, position, velocity, quaternion, euler, rate, gyro_bias)`` of a state and :func:`output`'s results."""
    return b.Pack((b.Bool(out(at)), b.Floats(state(0, indices=(XO, XO + 2, XO + 4))),
                   b.Floats(state(0, indices=(XO + 1, XO + 3, XO + 5))), b.Floats(state(Q, 4)),
                   b.Floats(out(at + 1, 3)), b.Floats(state(RATE, 3)), b.Floats(state(BG, 3))))


def _imu_functions() -> tuple:
    def new_state(start, size=1, indices=None):
        return b.Out("imu_step", start, size, indices)

    def bias_state(start, size=1, indices=None):
        return b.In("output", start, size, indices)

    step_doc = ("step(consts, state, dt, accel, gyro) -> (an, ae, ad, output) or None\n\n"
                "One firmware_py.estimation.kernel.imu_step: state is updated in place; output is\n"
                "(finite, position, velocity, quaternion, euler, rate, gyro_bias). None (state untouched)\n"
                "unless accel and gyro are three numbers each inside ACC_LIMIT and GYRO_LIMIT.")
    return (
        b.Function(
            "step", step_doc,
            params=(b.Buffer("consts", N_CONSTS), b.Buffer("state", N_STATE, writable=True), b.Number("dt"),
                    b.Numbers("accel", 3, bound=ACC_LIMIT), b.Numbers("gyro", 3, bound=GYRO_LIMIT)),
            calls=(b.Call("imu_step", (b.Part("consts"), b.Part("state"), b.Part("dt"), b.Part("accel"),
                                       b.Part("gyro")), stores=(("state", 0, new_state(0, N_STATE)),)),),
            result=b.Pack((*(b.Float(new_state(N_STATE + i)) for i in range(3)),
                           _packed_output(new_state, new_state, N_STATE + 3)))),
        b.Function(
            "output_step", "output_step(state) -> (finite, position, velocity, quaternion, euler, rate, gyro_bias)"
            "\n\nfirmware_py.estimation.kernel.output on a state buffer.",
            params=(b.Buffer("state", N_STATE),), calls=(b.Call("output", (b.Part("state"),)),),
            result=_packed_output(bias_state, lambda start, size=1: b.Out("output", start, size), 0)),
        b.Function(
            "accel_bias_step", "accel_bias_step(state) -> (x, y, z)\n\n"
            "firmware_py.estimation.kernel.accel_bias on a state buffer.",
            params=(b.Buffer("state", N_STATE),), calls=(b.Call("accel_bias", (b.Part("state"),)),),
            result=b.Floats(b.Out("accel_bias", 0, 3))),
    )


def _history_functions() -> tuple:
    pose_numbers = ("aw", "ax", "ay", "az", "gate2", "k", "ki")
    return (
        b.Function(
            "history_attitude", "history_attitude(hist, t_us, corr) -> q or None\n\n"
            "The attitude at t_us from hist, entries (t, q, c) in time order, carried forward by the\n"
            "corrections since (firmware_py.estimation.kernel.history_blend); None before the history.",
            params=(b.Object("hist"), b.Integer("t_us"), b.Numbers("corr", 4)),
            lookups=(b.HistoryLookup("q", "hist", "t_us", "corr", "history_blend"),),
            result=b.Floats(b.Part("q"))),
        b.Function(
            "pose_step", "pose_step(state, hist, t_m, aw, ax, ay, az, gate2, k, ki, corr, err2, dt)\n"
            "-> (cw, cx, cy, cz, applied, e2, err2) or None\n\n"
            "history_attitude(hist, t_m, corr) then pose_attitude_step with it; None (state untouched)\n"
            "if t_m is before the history.",
            params=(b.Buffer("state", N_STATE, writable=True), b.Object("hist"), b.Integer("t_m"),
                    *(b.Number(n) for n in pose_numbers), b.Numbers("corr", 4), b.Number("err2"), b.Number("dt")),
            lookups=(b.HistoryLookup("q", "hist", "t_m", "corr", "history_blend"),),
            calls=(b.Call("pose_attitude", (b.Part("state"), *(b.Part(n) for n in pose_numbers[:4]), b.Part("q"),
                                            *(b.Part(n) for n in pose_numbers[4:]), b.Part("corr"), b.Part("err2"),
                                            b.Part("dt")),
                          stores=(("state", 0, b.Out("pose_attitude", 0, N_STATE)),)),),
            result=b.Floats(b.Out("pose_attitude", N_STATE, None))),
        b.Function(
            "advance", "advance(state, inputs, horizon, t_next, moved) -> t1 or None\n\n"
            "Run firmware_py.estimation.kernel.delayed_step over the leading steps (t0, t1, dt, an, ae, ad,\n"
            "moved) of inputs while t1 <= horizon and (t_next is None or t1 <= t_next), removing them:\n"
            "state updated in place; returns the t1 of the last one run (None if none).",
            params=(b.Buffer("state", N_STATE, writable=True), b.Object("inputs"), b.Integer("horizon"),
                    b.Integer("t_next", optional=True), b.Numbers("moved", 2)),
            loop=b.Drain("delayed_step", "state", N_STATE, "inputs", item_size=7, time_index=1, limit="horizon",
                         next_limit="t_next", numbers=(2, 6), marker="moved", marker_index=6, marker_size=2,
                         store_at=XD)),
    )


EXTENSION = b.Extension(
    module="firmware_py.estimation._native", source=Path(__file__).with_name("_native.c"), what="the estimator kernel",
    header="""Generated by `python -m firmware_py.codegen` from firmware_py/estimation/kernel.py,
attitude_kernel.py and position_kernel.py: do not edit. Compile without floating-point
contraction (-ffp-contract=off) so that the results are bit-identical to the interpreted
estimator.""",
    kernels=(b.Kernel("imu_step", _imu_flat, N_CONSTS + N_STATE + N_FRAME), b.Kernel("output", output, N_STATE),
             b.Kernel("accel_bias", accel_bias, N_STATE), b.Kernel("history_blend", history_blend, 24),
             b.Kernel("delayed_step", _on_flat(delayed_step), N_STATE + 9),
             *(b.Kernel(k, _on_flat(_TRACED[k]), N_STATE + len(_ON_STATE[k][1])) for k in _ON_STATE)),
    functions=(*_imu_functions(), *_history_functions(), *(_on_state_function(k) for k in _ON_STATE)),
)
"""The compiled extension: its traced functions and its Python functions (see :mod:`firmware_py.codegen.bindings`)."""

NATIVE = EXTENSION.load()
"""The compiled kernel, or None (then the interpreted forms run)."""

step = NATIVE.step if NATIVE is not None else step_python
"""``step(consts, state, dt, accel, gyro) -> (an, ae, ad, output) or None``: one :func:`imu_step`.

``state`` is updated in place; ``output`` is ``(finite, position, velocity, quaternion,
euler, rate, gyro_bias)``. None, the state untouched, unless :func:`imu_sample` accepts the
samples."""

output_step = NATIVE.output_step if NATIVE is not None else output_step_python
"""``output_step(state) -> output``: :func:`output` on the state, packed as by :func:`step`."""

accel_bias_step = NATIVE.accel_bias_step if NATIVE is not None else accel_bias_python
"""``accel_bias_step(state) -> (x, y, z)``: :func:`accel_bias` (m/s^2, FRD)."""

history_attitude = NATIVE.history_attitude if NATIVE is not None else history_attitude_python
"""``history_attitude(hist, t_us, corr) -> q or None``: the best estimate of the attitude at an earlier instant.

``hist`` holds each frame's ``(t_us, q, c)``, ``c`` the product of the world-frame
corrections made up to then; the corrections since (``corr c^-1``) apply on the left, and an
instant between two entries is interpolated (:func:`history_blend`)."""

pose_step = NATIVE.pose_step if NATIVE is not None else pose_python
"""``pose_step(state, hist, t_m, aw, ax, ay, az, gate2, k, ki, corr, err2, dt) -> results or None``:
:func:`history_attitude` at ``t_m`` (``corr`` the correction product, a tuple), then
:func:`pose_attitude_step` with it; None, the state untouched, before the history."""

rotate_step = NATIVE.rotate_step if NATIVE is not None else rotate_python
"""``rotate_step(state, rx, ry, rz, ki, ex, ey, ez, with_bias, cw, cx, cy, cz) -> (cw, cx, cy, cz)``:
one :func:`rotate`, ``state`` updated in place."""

pose_attitude_step = NATIVE.pose_attitude_step if NATIVE is not None else pose_attitude_python
"""``pose_attitude_step(state, aw, ..., dt) -> (cw, cx, cy, cz, applied, e2, err2)``: one :func:`pose_attitude`."""

advance = NATIVE.advance if NATIVE is not None else advance_python
"""``advance(state, inputs, horizon, t_next, moved) -> t1 or None``: :func:`delayed_step` over buffered steps.

``inputs`` (a deque) holds ``(t0, t1, dt, an, ae, ad, moved_then)``; the leading ones run and
are removed while ``t1 <= horizon`` and (unless ``t_next`` is None) ``t1 <= t_next``. A step
whose ``moved_then`` is not the object ``moved`` is adjusted by the difference. ``state`` is
updated in place; returns the ``t1`` of the last step run (None if none ran)."""

h_pos_step = NATIVE.h_pos_step if NATIVE is not None else h_pos_python
"""``h_pos_step(state, *c) -> (u..., applied, yn, ye)``: one :func:`fuse_h_pos`, ``state`` updated in place."""
h_vel_step = NATIVE.h_vel_step if NATIVE is not None else h_vel_python
"""``h_vel_step(state, *c) -> (u..., applied, yn, ye)``: one :func:`fuse_h_vel`."""
v_pos_step = NATIVE.v_pos_step if NATIVE is not None else v_pos_python
"""``v_pos_step(state, *c) -> (u..., applied, y)``: one :func:`fuse_v_pos`."""
v_vel_step = NATIVE.v_vel_step if NATIVE is not None else v_vel_python
"""``v_vel_step(state, *c) -> (u..., applied, y)``: one :func:`fuse_v_vel`."""
baro_step = NATIVE.baro_step if NATIVE is not None else baro_python
"""``baro_step(state, *c) -> (u..., applied, y)``: one :func:`fuse_baro`."""
mag_step = NATIVE.mag_step if NATIVE is not None else mag_python
"""``mag_step(state, *c) -> (cw, cx, cy, cz, status, err)``: one :func:`mag_heading`."""


def generate_c() -> str:
    """The C source of ``firmware_py.estimation._native`` for the current kernel."""
    return EXTENSION.generate_c()
