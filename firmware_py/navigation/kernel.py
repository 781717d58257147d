"""The figure-8 reference's per-sample arithmetic, interpreted or compiled.

:func:`smoothstep9` (the degree-9 rest-to-rest step of every smooth reference) and
:func:`figure8_point` (one sample of :class:`~firmware_py.navigation.trajectory.Figure8`:
position and its first four derivatives) are plain scalar Python with their branches
written through ``ops``; :mod:`firmware_py.codegen` traces them into
``firmware_py/navigation/_native.c``, which the package build compiles into the extension
``firmware_py.navigation._native``. Both paths perform the same floating-point operations
in the same order and give bit-identical samples; without a C compiler, or with
``MMC_NATIVE=0``, :func:`figure8_python` runs. A figure-8 is sampled every control step
(250 Hz): 5.3 µs interpreted, under 1 µs compiled.

``consts`` (:data:`N_CONSTS` doubles, laid out as :data:`FIGURE8_CONSTS`) holds what
:class:`~firmware_py.navigation.trajectory.Figure8` precomputes: the carrier amplitudes of
the derivatives, the envelope's ramp powers and the axes of its plane.
"""

from __future__ import annotations

import logging
from pathlib import Path

from firmware_py.codegen import FLOAT_OPS
from firmware_py.codegen import bindings as b

__all__ = [
    "EXTENSION", "FIGURE8_CONSTS", "N_CONSTS", "NATIVE", "figure8", "figure8_envelope", "figure8_point",
    "figure8_python", "generate_c", "smoothstep9",
]

log = logging.getLogger(__name__)

FIGURE8_CONSTS = (
    "omega", "a1", "a2", "u1", "u2", "u3", "u4", "v1", "v2", "v3", "v4", "ramp", "ramp2", "ramp3", "ramp4",
    "full_end", "duration", "hn", "he", "vn", "ve", "vd", "cn", "ce", "cd",
)
N_CONSTS = len(FIGURE8_CONSTS)
_ZERO5 = (0.0, 0.0, 0.0, 0.0, 0.0)
_ONE5 = (1.0, 0.0, 0.0, 0.0, 0.0)


def _zero(tau, ops):
    return _ZERO5


def _one(tau, ops):
    return _ONE5


def _inside(tau, ops):
    u = tau * (1.0 - tau)
    du = 1.0 - 2.0 * tau
    u2 = u * u
    s = tau * tau * tau * tau * tau * (126.0 + tau * (-420.0 + tau * (540.0 + tau * (-315.0 + 70.0 * tau))))
    return (
        s,
        630.0 * u2 * u2,
        2520.0 * u2 * u * du,
        7560.0 * u2 * du * du - 5040.0 * u2 * u,
        15120.0 * u * du * du * du - 45360.0 * u2 * du,
    )


def _below_one(tau, ops):
    return ops.cond(tau >= 1.0, _one, _inside, (tau, ops))


def smoothstep9(tau: float, ops=FLOAT_OPS) -> tuple[float, float, float, float, float]:
    """The degree-9 rest-to-rest step and its first four derivatives with respect to ``tau``.

    ``s = 126 tau^5 - 420 tau^6 + 540 tau^7 - 315 tau^8 + 70 tau^9`` on [0, 1]; it is clamped
    to 0 / 1 outside. Its first derivative is ``630 (tau (1 - tau))^4``, so derivatives 1-4
    vanish at both ends. On floats (``ops`` :data:`~firmware_py.codegen.FLOAT_OPS`) the clamps are
    plain ``if`` tests: the take-off, landing and waypoint references call it every control
    step in Python.

    Returns
    -------
    tuple of float
        ``(s, s', s'', s''', s'''')``.
    """
    if ops is FLOAT_OPS:
        if tau <= 0.0:
            return _ZERO5
        if tau >= 1.0:
            return _ONE5
        return _inside(tau, ops)
    return ops.cond(tau <= 0.0, _zero, _below_one, (tau, ops))


def _rise(c, t, ops):
    r = c[11]
    s0, s1, s2, s3, s4 = smoothstep9(t / r, ops)
    return s0, s1 / r, s2 / c[12], s3 / c[13], s4 / c[14]


def _fall(c, t, ops):
    r = c[11]
    s0, s1, s2, s3, s4 = smoothstep9((c[16] - t) / r, ops)
    return s0, -s1 / r, s2 / c[12], -s3 / c[13], s4 / c[14]


def _full_amplitude(c, t, ops):
    return _ONE5


def _after_rise(c, t, ops):
    return ops.cond(t > c[15], _fall, _full_amplitude, (c, t, ops))


def figure8_envelope(c, t, ops=FLOAT_OPS) -> tuple[float, float, float, float, float]:
    """The figure-8's amplitude envelope and its first four derivatives at ``t``.

    It rises over the first ramp, stays at 1 between the ramps and falls over the last one
    (constants ``c``, :data:`FIGURE8_CONSTS`).
    """
    return ops.cond(t < c[11], _rise, _after_rise, (c, t, ops))


def _carriers(u0, u1, u2, u3, u4, v0, v1, v2, v3, v4):
    return u0, u1, u2, u3, u4, v0, v1, v2, v3, v4


def _enveloped(c, t, ops, u0, u1, u2, u3, u4, v0, v1, v2, v3, v4):
    e0, e1, e2, e3, e4 = figure8_envelope(c, t, ops)
    # Leibniz rule for the product e * carrier.
    p0, p1, p2 = e0 * u0, e0 * u1 + e1 * u0, e0 * u2 + 2.0 * e1 * u1 + e2 * u0
    p3 = e0 * u3 + 3.0 * (e1 * u2 + e2 * u1) + e3 * u0
    p4 = e0 * u4 + 4.0 * (e1 * u3 + e3 * u1) + 6.0 * e2 * u2 + e4 * u0
    q0, q1, q2 = e0 * v0, e0 * v1 + e1 * v0, e0 * v2 + 2.0 * e1 * v1 + e2 * v0
    q3 = e0 * v3 + 3.0 * (e1 * v2 + e2 * v1) + e3 * v0
    q4 = e0 * v4 + 4.0 * (e1 * v3 + e3 * v1) + 6.0 * e2 * v2 + e4 * v0
    return p0, p1, p2, p3, p4, q0, q1, q2, q3, q4


def figure8_point(c, t, ops=FLOAT_OPS) -> tuple:
    """One figure-8 sample at ``t`` inside ``(0, duration)``: 15 values.

    Position, velocity, acceleration, jerk and snap (NED, three each) of the curve
    ``centre + h e(t) a1 sin(w t) + v e(t) a2 sin(2 w t)``, ``e`` the envelope (1 between
    the ramps), from the constants ``c`` (:data:`FIGURE8_CONSTS`).
    """
    wt = c[0] * t
    s1, c1 = ops.sin(wt), ops.cos(wt)
    s2, c2 = 2.0 * s1 * c1, 1.0 - 2.0 * s1 * s1
    # Carrier derivatives 0..4 of u = a1 sin(w t) and v = a2 sin(2 w t).
    carriers = (c[1] * s1, c[3] * c1, c[4] * s1, c[5] * c1, c[6] * s1,
                c[2] * s2, c[7] * c2, c[8] * s2, c[9] * c2, c[10] * s2)
    full = (c[11] <= t) & (t <= c[15])  # between the ramps: no envelope
    p0, p1, p2, p3, p4, q0, q1, q2, q3, q4 = ops.cond(
        full, _carriers, lambda *v: _enveloped(c, t, ops, *v), carriers)
    hn, he, vn, ve, vd, cn, ce, cd = c[17], c[18], c[19], c[20], c[21], c[22], c[23], c[24]
    return (
        cn + hn * p0 + vn * q0, ce + he * p0 + ve * q0, cd + vd * q0,
        hn * p1 + vn * q1, he * p1 + ve * q1, vd * q1,
        hn * p2 + vn * q2, he * p2 + ve * q2, vd * q2,
        hn * p3 + vn * q3, he * p3 + ve * q3, vd * q3,
        hn * p4 + vn * q4, he * p4 + ve * q4, vd * q4,
    )


def figure8_python(consts, t: float) -> tuple:
    """Interpreted :func:`figure8`."""
    if len(consts) != N_CONSTS:
        raise ValueError(f"figure8: consts must hold {N_CONSTS} numbers")
    if isinstance(t, (str, bytes)):
        raise TypeError(f"figure8: t must be a number, got {type(t).__name__}")
    o = figure8_point(consts, float(t))
    return (o[0], o[1], o[2]), (o[3], o[4], o[5]), (o[6], o[7], o[8]), (o[9], o[10], o[11]), (o[12], o[13], o[14])


# ---------------------------------------------------------------------- the compiled extension
def _figure8_flat(v, ops):
    return figure8_point(v, v[N_CONSTS], ops)


EXTENSION = b.Extension(
    module="firmware_py.navigation._native", source=Path(__file__).with_name("_native.c"),
    what="the figure-8 reference",
    header="""Generated by `python -m firmware_py.codegen` from firmware_py/navigation/kernel.py:
do not edit. Compile without floating-point contraction (-ffp-contract=off) so that the
results are bit-identical to the interpreted reference arithmetic.""",
    kernels=(b.Kernel("figure8", _figure8_flat, N_CONSTS + 1),),
    functions=(b.Function(
        "figure8", "figure8(consts, t) -> (position, velocity, acceleration, jerk, snap)\n\n"
        f"firmware_py.navigation.kernel.figure8_point of the constants (a buffer of {N_CONSTS} doubles)\n"
        "at t, as five (north, east, down) tuples.",
        params=(b.Buffer("consts", N_CONSTS), b.Number("t")),
        calls=(b.Call("figure8", (b.Part("consts"), b.Part("t"))),),
        result=b.Pack(tuple(b.Floats(b.Out("figure8", 3 * i, 3)) for i in range(5)))),),
)
"""The compiled extension: its traced function and its Python function (see :mod:`firmware_py.codegen.bindings`)."""

NATIVE = EXTENSION.load()
"""The compiled reference arithmetic, or None (then :func:`figure8` is interpreted)."""

figure8 = NATIVE.figure8 if NATIVE is not None else figure8_python
"""``figure8(consts, t) -> (position, velocity, acceleration, jerk, snap)``: :func:`figure8_point`."""


def generate_c() -> str:
    """The C source of ``firmware_py.navigation._native`` for the current reference arithmetic."""
    return EXTENSION.generate_c()
