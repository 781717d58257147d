"""The paper's 3-DOF planar model (eqs. 58-60), its hover linearisation (eqs. 66-70) and ranks.

Frames: the paper's planar coordinates are (y, z, phi) with z up. In this project's frames
y_paper = east, z_paper = -down (altitude) and phi_paper = -roll (the paper's positive
phi rolls the vehicle to the left; its eq. 60 gives phi'' = -2 mu u1 Upsilon / I_xx where
our FRD roll gets +2 mu T Upsilon / I_xx). docs/model.md maps the frames in full.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import control
import numpy as np

from firmware_py.interface.airframe import Airframe

__all__ = ["PlanarModel", "controllability_rank", "observability_rank"]


@dataclass(frozen=True)
class PlanarModel:
    """3-DOF planar model. State X = [y, z, phi, y', z', phi'], input u = [u1, u2].

    ``u1 = b (Omega_1^2 + Omega_2^2)`` is the total thrust (N), ``u2 = Upsilon`` the lateral
    mass displacement (m). The paper's assumptions: constant diagonal inertia (the hover
    value), no moving-mass momentum terms, theta = psi = 0, chi = 0, no external loads.
    """

    mass_kg: float
    mass_ratio: float
    inertia_xx_kg_m2: float
    gravity_m_s2: float

    @classmethod
    def from_airframe(cls, airframe: Airframe) -> "PlanarModel":
        """The planar model of an airframe (inertia about the CoG with the masses centred)."""
        return cls(airframe.total_mass_kg, airframe.mass_ratio, airframe.hover_inertia_kg_m2()[0],
                   airframe.gravity_m_s2)

    def derivatives(self, x, u) -> list[float]:
        """dX/dt of eqs. (58)-(60)."""
        _, _, phi, yd, zd, phid = x
        u1, u2 = u
        return [
            yd, zd, phid,
            -math.sin(phi) * u1 / self.mass_kg,
            math.cos(phi) * u1 / self.mass_kg - self.gravity_m_s2,
            -2.0 * self.mass_ratio * u1 * u2 / self.inertia_xx_kg_m2,
        ]

    def hover_input(self) -> tuple[float, float]:
        """Equilibrium input (u1 = M g, u2 = 0)."""
        return (self.mass_kg * self.gravity_m_s2, 0.0)

    def linearize(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """A, B, C, D of eq. (70) at hover; outputs y and z."""
        g, m = self.gravity_m_s2, self.mass_kg
        a = np.zeros((6, 6))
        a[0, 3] = a[1, 4] = a[2, 5] = 1.0
        a[3, 2] = -g
        b = np.zeros((6, 2))
        b[4, 0] = 1.0 / m
        b[5, 1] = -2.0 * self.mass_ratio * m * g / self.inertia_xx_kg_m2
        c = np.zeros((2, 6))
        c[0, 0] = c[1, 1] = 1.0
        return a, b, c, np.zeros((2, 2))

    def state_space(self) -> control.StateSpace:
        """The linearisation as a python-control system."""
        return control.ss(*self.linearize())

    def step_rk4(self, x, u, dt_s: float) -> list[float]:
        """One RK4 step of the nonlinear planar model with the input held."""
        k1 = self.derivatives(x, u)
        k2 = self.derivatives([a + 0.5 * dt_s * b for a, b in zip(x, k1)], u)
        k3 = self.derivatives([a + 0.5 * dt_s * b for a, b in zip(x, k2)], u)
        k4 = self.derivatives([a + dt_s * b for a, b in zip(x, k3)], u)
        return [a + dt_s / 6.0 * (b1 + 2.0 * b2 + 2.0 * b3 + b4) for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4)]


def controllability_rank(a: np.ndarray, b: np.ndarray) -> int:
    """Rank of [B, AB, ..., A^(n-1) B]."""
    return int(np.linalg.matrix_rank(control.ctrb(a, b)))


def observability_rank(a: np.ndarray, c: np.ndarray) -> int:
    """Rank of [C; CA; ...; CA^(n-1)]."""
    return int(np.linalg.matrix_rank(control.obsv(a, c)))
