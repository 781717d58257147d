"""One physics step and the ground-truth outputs of the vehicle, interpreted or compiled.

:func:`substep` (actuator responses over the step, then one RK4 step of
:mod:`sitl.dynamics`) and :func:`truth_outputs` are the plant's whole numerical work.
They are plain scalar Python; :mod:`firmware_py.codegen` traces them into ``sitl/_native.c``,
which the package build compiles into the extension ``sitl._native``. The compiled
functions perform the same floating-point operations in the same order, so both paths
give bit-identical trajectories (a test checks it); without a C compiler at install
time, or with ``MMC_NATIVE=0`` in the environment, the interpreted path runs.

Both paths work on flat buffers of doubles (``array.array('d')`` or numpy), one row per
vehicle:

* ``consts``: :class:`~sitl.dynamics.DynamicsParams`, :class:`~sitl.actuators.StepConstants`,
  the held command ``(omega1, omega2, chi, ups)`` and the step ``h``;
* ``state``: the 13 integrated states, the actuator state ``(chi, ups, omega1, omega2)``,
  and the driven coordinates (:data:`~sitl.dynamics.Kinematics`) at the end of the step;
* ``varying``: the air velocity (NED) of each step (one row per step, or one row for all).
"""

from __future__ import annotations

import logging
import math
from array import array
from pathlib import Path

from firmware_py.codegen import bindings as b
from firmware_py.codegen.rotation import euler_zyx, matrix_rotate, rotation_matrix
from firmware_py.interface.messages import TruthState

from . import dynamics as dyn
from .actuators import StepConstants, stage_kinematics

__all__ = [
    "CMD_OFFSET", "EXTENSION", "N_CONSTS", "N_STATE", "N_STATE_ROW", "N_VARYING", "NATIVE", "TRUTH_GROUPS", "euler_zyx",
    "generate_c", "pack_consts", "run", "substep", "truth", "truth_fields", "truth_outputs", "unpack_consts",
]

log = logging.getLogger(__name__)

_N_PARAMS = len(dyn.DynamicsParams.__dataclass_fields__)
_N_STEP = len(StepConstants._fields)
CMD_OFFSET = _N_PARAMS + _N_STEP
"""Offset of the held command ``(omega1, omega2, chi, ups)`` in a consts row (then ``h``)."""
N_CONSTS = CMD_OFFSET + 5
N_STATE = 13 + 4  # integrated state, actuator state
N_KIN = 10
N_STATE_ROW = N_STATE + N_KIN
N_VARYING = 3

TRUTH_GROUPS = (
    ("position_ned_m", 3), ("velocity_ned_m_s", 3), ("quaternion_wxyz", 4), ("euler_rad", 3),
    ("angular_velocity_frd_rad_s", 3), ("angular_acceleration_frd_rad_s2", 3), ("specific_force_imu_frd_m_s2", 3),
    ("cog_position_ned_m", 3), ("cog_velocity_ned_m_s", 3), ("mass_position_m", 2), ("mass_velocity_m_s", 2),
    ("rotor_speed_rad_s", 2), ("thrust_n", 1), ("wind_ned_m_s", 3),
)
"""The fields of :class:`~firmware_py.interface.messages.TruthState` between ``time_s`` and ``on_ground``, with
their sizes (1: a float, else a tuple), in the order :func:`truth_fields` returns them."""
_ON_GROUND_DEPTH_M = -1e-3  # a foot less than 1 mm above the ground counts as standing on it


def pack_consts(params: dyn.DynamicsParams, step: StepConstants, command, h: float) -> list[float]:
    """One ``consts`` row."""
    return [*(getattr(params, f) for f in dyn.DynamicsParams.__dataclass_fields__), *step, *command, h]


def substep(p, sc, cmd, h, y, act, wind, ops=dyn.SCALAR_OPS):
    """Advance one physics step with the command held.

    Parameters
    ----------
    p : DynamicsParams
    sc : StepConstants
        For the step ``h``.
    cmd : sequence
        ``(omega1, omega2, chi, ups)``, sanitised.
    h : float
        Step (s).
    y : sequence
        State (see :func:`sitl.dynamics.derivatives`).
    act : sequence
        ``(chi, ups, omega1, omega2)`` at the start of the step.
    wind : sequence
        Air velocity over the step (NED, m/s).

    Returns
    -------
    y, act, kin : list, tuple, tuple
        State, actuator state and driven coordinates at the end of the step.
    """
    kin0, kinm, kin1 = stage_kinematics(sc, act, cmd, h, ops)
    y1 = dyn.rk4_step(p, y, h, kin0, kinm, kin1, wind, ops)
    return y1, (kin1[0], kin1[3], kin1[6], kin1[8]), kin1


def truth_outputs(p, y, kin, wind, ops=dyn.SCALAR_OPS) -> tuple:
    """Frame-centre motion, body rates and accelerations, IMU specific force, thrust, lowest foot.

    Returns
    -------
    tuple
        17 values: frame-centre position and velocity (NED), angular velocity and
        acceleration (FRD), specific force at the IMU (FRD), total thrust (N) and the
        depth of the lowest foot below the ground (m, negative above it).
    """
    mt = dyn.mass_terms(p, kin, ops)
    _, omega, force_b, torque_b, h_b = dyn.derivatives(p, y, mt, wind, ops, want_forces=True)
    alpha = dyn.angular_acceleration(p, kin, mt, omega, torque_b, h_b)
    cx, cy, cz, cdx, cdy = mt[:5]
    wx, wy, wz = omega
    r = rotation_matrix(y[6], y[7], y[8], y[9])
    # Frame-centre position and velocity: CoG - R c, v_c - R (omega x c + c').
    rc = matrix_rotate(r, (cx, cy, cz))
    pos = (y[0] - rc[0], y[1] - rc[1], y[2] - rc[2])
    roc = matrix_rotate(r, (wy * cz - wz * cy + cdx, wz * cx - wx * cz + cdy, wx * cy - wy * cx))
    vel = (y[3] - roc[0], y[4] - roc[1], y[5] - roc[2])
    # Specific force at the IMU: F/M + alpha x rho + omega x (omega x rho) - 2 omega x c' - c''.
    m_over = 2.0 * p.moving_mass_kg / p.total_mass_kg
    rho = (p.imu_x - cx, p.imu_y - cy, p.imu_z - cz)
    ax, ay, az = alpha
    wr = (wy * rho[2] - wz * rho[1], wz * rho[0] - wx * rho[2], wx * rho[1] - wy * rho[0])
    inv_m = 1.0 / p.total_mass_kg
    sf = (
        force_b[0] * inv_m + (ay * rho[2] - az * rho[1]) + (wy * wr[2] - wz * wr[1])
        - 2.0 * (-wz * cdy) - m_over * kin[2],
        force_b[1] * inv_m + (az * rho[0] - ax * rho[2]) + (wz * wr[0] - wx * wr[2])
        - 2.0 * (wz * cdx) - m_over * kin[5],
        force_b[2] * inv_m + (ax * rho[1] - ay * rho[0]) + (wx * wr[1] - wy * wr[0])
        - 2.0 * (wx * cdy - wy * cdx),
    )
    depth = None
    for sx in (1.0, -1.0):
        for sy in (1.0, -1.0):
            d = pos[2] + r[6] * sx * p.half_side_m + r[7] * sy * p.half_side_m + r[8] * p.gear_height_m
            depth = d if depth is None else ops.maximum(depth, d)
    return (*pos, *vel, *omega, *alpha, *sf, mt[14], depth)


def truth_fields(p, y, kin, wind, ops=dyn.SCALAR_OPS) -> tuple:
    """Every number of a :class:`~firmware_py.interface.messages.TruthState`, flat, in :data:`TRUTH_GROUPS` order.

    The last value is the depth of the lowest foot (``on_ground`` when it exceeds -1 mm).
    """
    out = truth_outputs(p, y, kin, wind, ops)
    return (*out[0:6], y[6], y[7], y[8], y[9], *euler_zyx(y[6], y[7], y[8], y[9], ops), *out[6:15],
            *y[0:6], kin[0], kin[3], kin[1], kin[4], kin[6], kin[8], out[15], *wind, out[16])


def truth_python(consts, state, varying, row: int, time_s: float, cls):
    """Interpreted :func:`truth`."""
    j = row * N_VARYING
    if row < 0 or len(varying) < j + N_VARYING or len(state) < N_STATE_ROW:
        raise ValueError("truth: buffer sizes do not match (consts, state, varying, row)")
    p, _ = _constants_of(consts, 0)
    values = truth_fields(p, state[:13], state[N_STATE:N_STATE_ROW], varying[j:j + N_VARYING])
    fields, k = [time_s], 0
    for _, size in TRUTH_GROUPS:
        fields.append(values[k] if size == 1 else tuple(values[k:k + size]))
        k += size
    fields.append(values[k] > _ON_GROUND_DEPTH_M)
    return cls(*fields)


# ---------------------------------------------------------------------- flat-buffer forms
def unpack_consts(row):
    """``(params, step_constants, command, h)`` of a consts row (or of the columns of a batch, transposed)."""
    p = dyn.DynamicsParams(*row[:_N_PARAMS])
    sc = StepConstants(*row[_N_PARAMS:CMD_OFFSET])
    return p, sc, tuple(row[CMD_OFFSET:CMD_OFFSET + 4]), row[CMD_OFFSET + 4]


def _substep_flat(v, ops):
    p, sc, cmd, h = unpack_consts(v[:N_CONSTS])
    s, w = N_CONSTS, N_CONSTS + N_STATE
    y, act, kin = substep(p, sc, cmd, h, v[s:s + 13], v[s + 13:w], v[w:w + N_VARYING], ops)
    return (*y, *act, *kin)


def _truth_flat(v, ops):
    p = dyn.DynamicsParams(*v[:_N_PARAMS])
    s = N_CONSTS
    return truth_fields(p, v[s:s + 13], v[s + N_STATE:s + N_STATE_ROW], v[s + N_STATE_ROW:], ops)


_unpacked: dict[bytes, tuple] = {}  # params and step constants of recently seen consts rows


def _constants_of(consts, start: int) -> tuple:
    """``(params, step_constants)`` of the consts row at ``start`` (memoised: they rarely change)."""
    key = bytes(array("d", consts[start:start + CMD_OFFSET]))
    hit = _unpacked.get(key)
    if hit is None:
        if len(_unpacked) > 64:
            _unpacked.clear()
        row = consts[start:start + CMD_OFFSET]
        hit = _unpacked[key] = (dyn.DynamicsParams(*row[:_N_PARAMS]), StepConstants(*row[_N_PARAMS:CMD_OFFSET]))
    return hit


def run_python(consts, state, varying, count: int) -> int:
    """Interpreted :func:`run`."""
    vehicles = len(consts) // N_CONSTS
    if len(consts) != vehicles * N_CONSTS or len(state) != vehicles * N_STATE_ROW:
        raise ValueError("consts and state do not describe the same number of vehicles")
    broadcast = len(varying) == N_VARYING
    if not broadcast and len(varying) != count * N_VARYING:
        raise ValueError(f"varying has {len(varying)} values, need {N_VARYING} or {count * N_VARYING}")
    done_min = count
    isfinite = math.isfinite
    for v in range(vehicles):
        start = v * N_CONSTS
        p, sc = _constants_of(consts, start)
        cmd, h = tuple(consts[start + CMD_OFFSET:start + CMD_OFFSET + 4]), consts[start + CMD_OFFSET + 4]
        base = v * N_STATE_ROW
        y, act, row = list(state[base:base + 13]), tuple(state[base + 13:base + N_STATE]), None
        for i in range(count):
            j = 0 if broadcast else i * N_VARYING
            y1, act1, kin1 = substep(p, sc, cmd, h, y, act, varying[j:j + N_VARYING])
            if not all(map(isfinite, y1)) or not all(map(isfinite, kin1)):
                done_min = min(done_min, i)
                break
            y, act, row = y1, act1, (y1, act1, kin1)
        if row is not None:
            state[base:base + N_STATE_ROW] = array("d", [*row[0], *row[1], *row[2]])
    return done_min


# ---------------------------------------------------------------------- the compiled extension
def _truth_record() -> b.Record:
    fields, k = {"time_s": b.Arg("time_s")}, 0
    for name, size in TRUTH_GROUPS:
        fields[name] = b.Float(b.Out("truth", k)) if size == 1 else b.Floats(b.Out("truth", k, size))
        k += size
    fields["on_ground"] = b.Above(b.Out("truth", k), _ON_GROUND_DEPTH_M)
    return b.Record(TruthState, fields, param="cls")


EXTENSION = b.Extension(
    module="sitl._native", source=Path(__file__).with_name("_native.c"), what="the plant",
    header="""Generated by `python -m firmware_py.codegen` from sitl/kernel.py, sitl/dynamics.py and
sitl/actuators.py: do not edit. Compile without floating-point contraction
(-ffp-contract=off) so that the results are bit-identical to the interpreted equations.""",
    kernels=(b.Kernel("substep", _substep_flat, N_CONSTS + N_STATE + N_VARYING),
             b.Kernel("truth", _truth_flat, N_CONSTS + N_STATE_ROW + N_VARYING)),
    functions=(
        b.Function(
            "run", "run(consts, state, varying, count) -> int\n\n"
            "Advance every vehicle (one consts and one state row each) by count physics steps.\n"
            "Returns count, or the first step at which some vehicle's state stopped being finite\n"
            "(that vehicle keeps its last finite state).",
            params=(b.Buffer("consts"), b.Buffer("state", writable=True), b.Buffer("varying"), b.Integer("count")),
            loop=b.Steps("substep", "consts", N_CONSTS, "state", N_STATE_ROW, N_STATE, "varying", N_VARYING,
                         "count")),
        b.Function(
            "truth", "truth(consts, state, varying, row, time_s, cls) -> cls instance\n\n"
            "The first vehicle's ground truth, with the air velocity of varying row `row`, as\n"
            "cls(time_s, *fields, on_ground): the fields of TRUTH_GROUPS, tuples or floats.",
            params=(b.Buffer("consts"), b.Buffer("state"), b.Buffer("varying"), b.Integer("row"), b.Object("time_s"),
                    b.Object("cls")),
            calls=(b.Call("truth", (b.Part("consts", 0, N_CONSTS), b.Part("state", 0, N_STATE_ROW),
                                    b.Row("varying", "row", N_VARYING, N_VARYING))),),
            result=_truth_record()),
    ),
)
"""The compiled extension: its traced functions and its Python functions (see :mod:`firmware_py.codegen.bindings`)."""

NATIVE = EXTENSION.load()
"""The compiled kernel, or None (then :func:`run` and :func:`truth` are interpreted)."""

run = NATIVE.run if NATIVE is not None else run_python
"""``run(consts, state, varying, count) -> int``: advance every vehicle ``count`` steps.

Returns ``count``, or the first step at which a vehicle's state stopped being finite
(that vehicle keeps its last finite state)."""

truth = NATIVE.truth if NATIVE is not None else truth_python
"""``truth(consts, state, varying, row, time_s, cls)``: the first vehicle's ground truth as
``cls(time_s, *fields, on_ground)``, the fields of :data:`TRUTH_GROUPS` from :func:`truth_fields`."""


def generate_c() -> str:
    """The C source of ``sitl._native`` for the current equations."""
    return EXTENSION.generate_c()
