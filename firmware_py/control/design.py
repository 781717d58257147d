"""LQR design on the linearised hover model: four decoupled channels with actuator lags.

Linearised about hover (``T = M g``, level, masses centred), the vehicle splits into four
single-input channels (docs/control.md derives them). Errors are taken in the heading
frame (forward, right, down) and the body frame; each channel includes the first-order
lag of its actuator and, when integral action is on, the integral of its tracked output:

* ``roll``   (lateral):      [right, v_right, roll, p, tau_x, int right];  u = tau_x command
  ``v_right' = g roll``, ``p' = tau_x / J_xx``, ``tau_x' = (u - tau_x) / tau_servo``
* ``pitch``  (longitudinal): [fwd, v_fwd, pitch, q, tau_y, int fwd];       u = tau_y command
  ``v_fwd' = -g pitch``, ``q' = tau_y / J_yy``, ``tau_y' = (u - tau_y) / tau_servo``
* ``thrust`` (vertical):     [down, v_down, T, int down];                  u = T command
  ``v_down' = -T / M``, ``T' = (u - T) / tau_rotor``
* ``yaw``:                   [yaw, r, tau_z, int yaw];                     u = tau_z command
  ``r' = tau_z / J_zz``, ``tau_z' = (u - tau_z) / tau_rotor``

Torque is the input of the attitude channels (not the mass position) because the moving
-mass torque ``2 mu T upsilon`` scales with thrust: the allocator divides by the actual
thrust, so the gains hold at any thrust. The mass servo lag becomes a torque lag.

:func:`design` refuses (raises :class:`DesignError`) a singular or unstabilisable design
before any flight: non-finite or non-symmetric weights, R not positive definite, Q not
positive semi-definite, an uncontrollable channel or an unstable closed loop.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np
import scipy.linalg

__all__ = ["ChannelDesign", "ChannelModel", "DesignError", "DesignReport", "channel_models", "design", "design_channel", "lqr"]

log = logging.getLogger(__name__)


class DesignError(ValueError):
    """The LQR design is singular or does not stabilise the model (refused before flight)."""


@dataclass(frozen=True)
class ChannelModel:
    """Linear model of one channel: ``x' = A x + B u``, tracked outputs ``y = C x``."""

    name: str
    states: tuple[str, ...]
    input: str
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray


@dataclass(frozen=True)
class ChannelDesign:
    """Result of one channel's LQR design.

    Attributes
    ----------
    name : str
    states : tuple of str
        State names with units, in gain order.
    input : str
    A, B, C, Q, R : list of list of float
        Model, tracked outputs and weights.
    gain : tuple of float
        ``K`` with ``u = -K x`` (``x`` = actual - reference).
    poles : tuple of complex
        Closed-loop eigenvalues of ``A - B K``.
    ctrb_rank, obsv_rank, n_states : int
        Ranks of the controllability matrix of (A, B) and the observability matrix of (A, C).
    design_time_s : float
    """

    name: str
    states: tuple[str, ...]
    input: str
    A: list
    B: list
    C: list
    Q: list
    R: list
    gain: tuple[float, ...]
    poles: tuple[complex, ...]
    ctrb_rank: int
    obsv_rank: int
    n_states: int
    design_time_s: float

    @property
    def slowest_pole(self) -> complex:
        """The closed-loop pole closest to the imaginary axis."""
        return max(self.poles, key=lambda p: p.real)


@dataclass(frozen=True)
class DesignReport:
    """All four channels' designs and what they were computed from."""

    airframe_name: str
    integral: bool
    channels: dict[str, ChannelDesign] = field(default_factory=dict)

    @property
    def gains(self) -> dict[str, tuple[float, ...]]:
        """Channel name -> gain row (plain floats)."""
        return {name: ch.gain for name, ch in self.channels.items()}

    def summary(self) -> str:
        """Human-readable report: gains, poles, ranks per channel."""
        lines = [f"LQR design for airframe {self.airframe_name!r} (integral action {'on' if self.integral else 'off'})"]
        for ch in self.channels.values():
            lines.append(f"[{ch.name}] input {ch.input}; ctrb rank {ch.ctrb_rank}/{ch.n_states}, "
                         f"obsv rank {ch.obsv_rank}/{ch.n_states}; {ch.design_time_s * 1e3:.2f} ms")
            lines.append("  K = " + ", ".join(f"{s} {k:+.5g}" for s, k in zip(ch.states, ch.gain)))
            lines.append("  poles = " + ", ".join(f"{p.real:.3f}{p.imag:+.3f}j" for p in ch.poles))
        return "\n".join(lines)


def channel_models(airframe, integral: bool = True, servo_tau_s: float | None = None) -> dict[str, ChannelModel]:
    """The four linearised hover channels of an airframe (see the module docstring).

    Parameters
    ----------
    airframe : firmware_py.interface.airframe.Airframe
        The nominal airframe the autopilot knows.
    integral : bool
        Append the integral of each tracked output as a state.
    servo_tau_s : float, optional
        Mass-servo time constant of the design model; the airframe's by default. A larger
        value stands for the slew limit, which slows the servo for large commands.
    """
    g = airframe.gravity_m_s2
    m = airframe.total_mass_kg
    jxx, jyy, jzz = airframe.hover_inertia_kg_m2()
    ts = max(airframe.servo_time_constant_s, servo_tau_s or 0.0)
    tr = airframe.rotor_time_constant_s

    def build(name, states, inp, a, tau):
        n = len(a)
        if integral:
            a = [row + [0.0] for row in a] + [[1.0] + [0.0] * n]
            states = states + (f"int {states[0].split()[0]} ({states[0].split('(')[-1][:-1]} s)",)
        a = np.array(a, dtype=float)
        b = np.zeros((a.shape[0], 1))
        b[len(states) - (2 if integral else 1), 0] = 1.0 / tau
        c_rows = [0] + ([a.shape[0] - 1] if integral else [])
        c = np.zeros((len(c_rows), a.shape[0]))
        for i, j in enumerate(c_rows):
            c[i, j] = 1.0
        return ChannelModel(name, states, inp, a, b, c)

    def attitude_chain(sign_g, inertia, tau):
        return [
            [0.0, 1.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, sign_g * g, 0.0, 0.0],
            [0.0, 0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 0.0, 1.0 / inertia],
            [0.0, 0.0, 0.0, 0.0, -1.0 / tau],
        ]

    return {
        "roll": build("roll", ("right (m)", "v_right (m/s)", "roll (rad)", "p (rad/s)", "tau_x (N m)"),
                      "tau_x command (N m)", attitude_chain(1.0, jxx, ts), ts),
        "pitch": build("pitch", ("fwd (m)", "v_fwd (m/s)", "pitch (rad)", "q (rad/s)", "tau_y (N m)"),
                       "tau_y command (N m)", attitude_chain(-1.0, jyy, ts), ts),
        "thrust": build("thrust", ("down (m)", "v_down (m/s)", "T (N)"), "T command (N)",
                        [[0.0, 1.0, 0.0], [0.0, 0.0, -1.0 / m], [0.0, 0.0, -1.0 / tr]], tr),
        "yaw": build("yaw", ("yaw (rad)", "r (rad/s)", "tau_z (N m)"), "tau_z command (N m)",
                     [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0 / jzz], [0.0, 0.0, -1.0 / tr]], tr),
    }


def _weights(params: Mapping, integral: bool) -> dict[str, tuple[list[float], float]]:
    def get(name):
        return float(params[name])

    xy = [get("LQR_Q_POS_XY"), get("LQR_Q_VEL_XY"), get("LQR_Q_ATT"), get("LQR_Q_RATE"), get("LQR_Q_TRQ_XY")]
    z = [get("LQR_Q_POS_Z"), get("LQR_Q_VEL_Z"), get("LQR_Q_THR")]
    yaw = [get("LQR_Q_YAW"), get("LQR_Q_YAWRATE"), get("LQR_Q_TRQ_Z")]
    if integral:
        xy.append(get("LQR_Q_INT_XY"))
        z.append(get("LQR_Q_INT_Z"))
        yaw.append(get("LQR_Q_INT_YAW"))
    return {
        "roll": (xy, get("LQR_R_TRQ_XY")),
        "pitch": (list(xy), get("LQR_R_TRQ_XY")),
        "thrust": (z, get("LQR_R_THR")),
        "yaw": (yaw, get("LQR_R_TRQ_Z")),
    }


def design_channel(model: ChannelModel, Q, R) -> ChannelDesign:
    """LQR gain of one channel, after checking that the design is well posed.

    Parameters
    ----------
    model : ChannelModel
    Q : array_like
        State weight, n x n (or a length-n diagonal).
    R : array_like
        Input weight, m x m (or a scalar / length-m diagonal).

    Raises
    ------
    DesignError
        Non-finite or non-symmetric weights, R not positive definite, Q not positive
        semi-definite, (A, B) not controllable, or an unstable closed loop.
    """
    started = time.perf_counter()
    a, b = np.asarray(model.A, float), np.asarray(model.B, float)
    n, m = b.shape
    q = np.asarray(Q, float)
    q = np.diag(q) if q.ndim == 1 else q
    r = np.atleast_1d(np.asarray(R, float))
    r = np.diag(r) if r.ndim == 1 else r
    where = f"LQR channel {model.name!r}"
    if q.shape != (n, n) or r.shape != (m, m):
        raise DesignError(f"{where}: Q must be {n}x{n} and R {m}x{m}, got {q.shape} and {r.shape}")
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(r)) and np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise DesignError(f"{where}: model or weights contain NaN or inf")
    if not (np.allclose(q, q.T) and np.allclose(r, r.T)):
        raise DesignError(f"{where}: Q and R must be symmetric")
    r_eig = np.linalg.eigvalsh(r)
    if r_eig.min() <= 1e-12 * max(1.0, abs(r_eig).max()):
        raise DesignError(f"{where}: R is not positive definite (smallest eigenvalue {r_eig.min():.3g}); "
                          "every input needs a positive weight")
    q_eig = np.linalg.eigvalsh(q)
    if q_eig.min() < -1e-9 * max(1.0, abs(q_eig).max()):
        raise DesignError(f"{where}: Q is not positive semi-definite (eigenvalue {q_eig.min():.3g})")
    ctrb_rank = int(np.linalg.matrix_rank(_krylov(a, b)))
    if ctrb_rank < n:
        raise DesignError(f"{where}: the model is not controllable (controllability rank {ctrb_rank} < {n}); "
                          "check gravity, inertia and actuator time constants")
    obsv_rank = int(np.linalg.matrix_rank(_krylov(a.T, np.asarray(model.C, float).T).T))
    try:
        k, poles = lqr(a, b, q, r)
    except (np.linalg.LinAlgError, ValueError) as exc:  # an ill-posed Riccati equation
        raise DesignError(f"{where}: the Riccati equation has no stabilising solution ({exc}); "
                          "a state with zero weight may be undetectable") from exc
    k = np.asarray(k, float)
    poles = np.asarray(poles, complex)
    if not np.all(np.isfinite(k)):
        raise DesignError(f"{where}: the gain is not finite")
    if poles.real.max() >= -1e-6:
        worst = poles[poles.real.argmax()]
        raise DesignError(f"{where}: the closed loop is not asymptotically stable (pole {worst:.4g}); "
                          "a state with zero weight (e.g. an integral) is not detectable")
    return ChannelDesign(
        name=model.name, states=model.states, input=model.input,
        A=a.tolist(), B=b.tolist(), C=np.asarray(model.C, float).tolist(), Q=q.tolist(), R=r.tolist(),
        gain=tuple(k[0].tolist()),
        poles=tuple(complex(p) for p in sorted(poles.tolist(), key=lambda p: (p.real, p.imag))),
        ctrb_rank=ctrb_rank, obsv_rank=obsv_rank, n_states=n,
        design_time_s=time.perf_counter() - started,
    )


def _krylov(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``[B, AB, ..., A^(n-1) B]``: the controllability matrix (of ``(A^T, C^T)``: the observability one, transposed)."""
    blocks = [b]
    for _ in range(a.shape[0] - 1):
        blocks.append(a @ blocks[-1])
    return np.hstack(blocks)


def lqr(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time LQR gain and closed-loop poles: ``K = R^-1 B^T X``, X the stabilising CARE solution.

    The arithmetic of ``control.lqr(a, b, q, r)`` without Slycot (``scipy.linalg.solve_continuous_are``,
    then the same solve and eigenvalues), so the gain is the same to the last bit (tests/test_control.py
    checks it against python-control); calling SciPy directly keeps python-control, which imports
    matplotlib.pyplot when imported (about 0.9 s and 10 MB), out of the autopilot.

    Returns
    -------
    k : ndarray, shape (m, n)
    poles : ndarray of complex, shape (n,)
    """
    a, b, q, r = (np.array(x, ndmin=2, dtype=float) for x in (a, b, q, r))
    x = scipy.linalg.solve_continuous_are(a, b, q, r)
    k = np.linalg.solve(r, b.T @ x)
    poles, _ = np.linalg.eig(a - b @ k)
    return k, poles


def design(airframe, params: Mapping) -> DesignReport:
    """Design the four channel gains for an airframe and the current weights.

    Parameters
    ----------
    airframe : firmware_py.interface.airframe.Airframe
    params : mapping
        ``LQR_*`` weights, ``LQR_SERVO_TAU`` and ``CTL_INT_EN`` (a ParamStore or a name ->
        value dict).

    Returns
    -------
    DesignReport

    Raises
    ------
    DesignError
        If any channel's design is refused (see :func:`design_channel`).

    Notes
    -----
    A design is kept by its inputs: the same airframe and weights give the same report object
    (the airframe is a frozen dataclass, compared by value).
    """
    integral = bool(int(params["CTL_INT_EN"]))
    servo_tau_s = float(params["LQR_SERVO_TAU"])
    weights = _weights(params, integral)
    key = (airframe, integral, servo_tau_s, tuple((tuple(q), r) for q, r in weights.values()))
    try:
        report = _DESIGNS.get(key)
    except TypeError:  # an airframe that cannot be hashed: designed every time
        key, report = None, None
    if report is not None:
        return report
    models = channel_models(airframe, integral, servo_tau_s)
    channels = {}
    for name, model in models.items():
        q, r = weights[name]
        channels[name] = design_channel(model, q, r)
    report = DesignReport(airframe_name=airframe.name, integral=integral, channels=channels)
    log.debug("%s", report.summary())
    if key is not None:
        if len(_DESIGNS) >= _DESIGNS_KEPT:
            _DESIGNS.clear()
        _DESIGNS[key] = report
    return report


#: Designs already made, by airframe and weights (a campaign's runs share their design airframe:
#: the same gains, solved once per worker); :data:`_DESIGNS_KEPT` at the most.
_DESIGNS: dict[tuple, DesignReport] = {}
_DESIGNS_KEPT = 64
