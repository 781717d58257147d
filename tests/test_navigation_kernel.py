"""The figure-8 reference kernel: compiled and interpreted alike, and equal to the code it replaced."""

from __future__ import annotations

import math
import os
import random
import shutil
import sysconfig

import pytest
from support.bits import bits

from firmware_py.navigation import kernel
from firmware_py.navigation.trajectory import Figure8, paper_figure8

FIGURE8S = [
    paper_figure8(centre_altitude_m=1.5),
    paper_figure8(ramp_s=0.0),  # the paper's abrupt start: no envelope
    paper_figure8(omega_rad_s=1.0, loops=0.5, ramp_s=2.5, heading_rad=0.7),
    Figure8((3.0, -2.0, -4.0), 0.5, 1.5, 0.8, 1.0, "horizontal", -2.0, 1.0),
    Figure8((0.0, 0.0, -1.0), 0.0, 0.0, 0.3, 0.0, "vertical", 0.0, 3.0),  # no amplitude, no full loop
]


def _old_smoothstep9(tau):
    """smoothstep9 as it was written before the kernel (the reference of the bit-for-bit comparison)."""
    if tau <= 0.0:
        return 0.0, 0.0, 0.0, 0.0, 0.0
    if tau >= 1.0:
        return 1.0, 0.0, 0.0, 0.0, 0.0
    u = tau * (1.0 - tau)
    du = 1.0 - 2.0 * tau
    u2 = u * u
    s = tau * tau * tau * tau * tau * (126.0 + tau * (-420.0 + tau * (540.0 + tau * (-315.0 + 70.0 * tau))))
    return (s, 630.0 * u2 * u2, 2520.0 * u2 * u * du, 7560.0 * u2 * du * du - 5040.0 * u2 * u,
            15120.0 * u * du * du * du - 45360.0 * u2 * du)


def _old_sample(f: Figure8, t_s: float) -> tuple:
    """Figure8.sample's arithmetic as it was before the kernel: the five vectors."""
    r, r2, r3, r4 = f._ramp_pow
    wt = f.omega * t_s
    s1, c1 = math.sin(wt), math.cos(wt)
    s2, c2 = 2.0 * s1 * c1, 1.0 - 2.0 * s1 * s1
    k1, k2, k3, k4 = f._u_amp
    u0, u1, u2, u3, u4 = f.a1 * s1, k1 * c1, k2 * s1, k3 * c1, k4 * s1
    k1, k2, k3, k4 = f._v_amp
    v0, v1, v2, v3, v4 = f.a2 * s2, k1 * c2, k2 * s2, k3 * c2, k4 * s2
    if f.ramp_s <= t_s <= f._full_end_s:
        p0, p1, p2, p3, p4 = u0, u1, u2, u3, u4
        q0, q1, q2, q3, q4 = v0, v1, v2, v3, v4
    else:
        if t_s < r:
            s = _old_smoothstep9(t_s / r)
            e0, e1, e2, e3, e4 = s[0], s[1] / r, s[2] / r2, s[3] / r3, s[4] / r4
        elif t_s > f._full_end_s:
            s = _old_smoothstep9((f.duration_s - t_s) / r)
            e0, e1, e2, e3, e4 = s[0], -s[1] / r, s[2] / r2, -s[3] / r3, s[4] / r4
        else:
            e0, e1, e2, e3, e4 = 1.0, 0.0, 0.0, 0.0, 0.0
        p0, p1, p2 = e0 * u0, e0 * u1 + e1 * u0, e0 * u2 + 2.0 * e1 * u1 + e2 * u0
        p3 = e0 * u3 + 3.0 * (e1 * u2 + e2 * u1) + e3 * u0
        p4 = e0 * u4 + 4.0 * (e1 * u3 + e3 * u1) + 6.0 * e2 * u2 + e4 * u0
        q0, q1, q2 = e0 * v0, e0 * v1 + e1 * v0, e0 * v2 + 2.0 * e1 * v1 + e2 * v0
        q3 = e0 * v3 + 3.0 * (e1 * v2 + e2 * v1) + e3 * v0
        q4 = e0 * v4 + 4.0 * (e1 * v3 + e3 * v1) + 6.0 * e2 * v2 + e4 * v0
    hn, he, _ = f.h_axis
    vn, ve, vd = f.v_axis
    cn, ce, cd = f.centre
    return ((cn + hn * p0 + vn * q0, ce + he * p0 + ve * q0, cd + vd * q0),
            (hn * p1 + vn * q1, he * p1 + ve * q1, vd * q1), (hn * p2 + vn * q2, he * p2 + ve * q2, vd * q2),
            (hn * p3 + vn * q3, he * p3 + ve * q3, vd * q3), (hn * p4 + vn * q4, he * p4 + ve * q4, vd * q4))


def _times(f: Figure8):
    """Instants across the curve, at and next to every boundary of its pieces."""
    rng = random.Random(3)
    marks = [f.ramp_s, f._full_end_s, f.duration_s, f.duration_s - f.ramp_s, 1e-300]
    for m in marks:
        yield from (m, math.nextafter(m, -math.inf), math.nextafter(m, math.inf))
    for _ in range(1500):
        yield rng.uniform(0.0, f.duration_s)
    yield math.nan


def test_compiled_and_interpreted_samples_equal_the_old_code_bit_for_bit():
    functions = [kernel.figure8_python] + ([kernel.NATIVE.figure8] if kernel.NATIVE is not None else [])
    n = 0
    for f in FIGURE8S:
        for t in _times(f):
            if not 0.0 < t < f.duration_s and not math.isnan(t):
                continue  # sample() answers those with the point at rest
            expected = bits(_old_sample(f, t))
            for function in functions:
                assert bits(function(f._consts, t)) == expected, (f.ramp_s, t, function)
            n += 1
    assert n > 7000


def test_sample_is_the_kernel_and_rests_outside():
    f = FIGURE8S[0]
    point = f.sample(12.5)
    assert tuple(point[:5]) == kernel.figure8(f._consts, 12.5) and point.yaw == f.heading
    assert f.sample(0.0) == f.sample(-1.0) == f._rest and f.sample(f.duration_s) == f._rest


def test_smoothstep9_is_the_old_one():
    for tau in (-1.0, 0.0, 1e-300, 0.25, 0.5, 0.999999, 1.0, 1.0 + 1e-16, 2.0, math.nan):
        assert bits(kernel.smoothstep9(tau)) == bits(_old_smoothstep9(tau))


def test_kernel_refuses_malformed_constants():
    functions = [kernel.figure8_python] + ([kernel.NATIVE.figure8] if kernel.NATIVE is not None else [])
    for function in functions:
        with pytest.raises((TypeError, ValueError)):
            function([0.0] * 3, 1.0)
        with pytest.raises(TypeError):
            function(FIGURE8S[0]._consts, "now")


def test_native_kernel_is_built_where_a_compiler_exists(monkeypatch):
    compiler = (sysconfig.get_config_var("CC") or "cc").split()[0]
    if os.environ.get("MMC_NATIVE") == "0" or shutil.which(compiler) is None:
        pytest.skip("no C compiler, or MMC_NATIVE=0: the interpreted path is the one in use")
    assert kernel.NATIVE is not None, "a C compiler exists but firmware_py.navigation._native was not built or is stale"
    assert kernel.figure8 is kernel.NATIVE.figure8
    monkeypatch.setenv("MMC_NATIVE", "0")
    assert kernel.EXTENSION.load() is None
