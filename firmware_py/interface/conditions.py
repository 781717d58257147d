"""The paper's Table 1 uncertainty conditions as named plant perturbations.

They change the plant's airframe only; the autopilot keeps its nominal model. Conditions
combine: ``apply_conditions(airframe, ["cond1", "cond3"])``.
"""

from __future__ import annotations

import dataclasses
from typing import Iterable

from .airframe import Airframe

__all__ = ["CONDITIONS", "apply_conditions", "parse_conditions"]

#: name -> (description, function of the airframe returning the changed fields)
CONDITIONS = {
    "cond1": ("body mass M_b +10 %", lambda a: {"body_mass_kg": a.body_mass_kg * 1.10}),
    "cond2": ("moving mass m +20 %", lambda a: {"moving_mass_kg": a.moving_mass_kg * 1.20}),
    "cond3": ("thrust axis tilted 5 deg (about body x)", lambda a: {"rotor_tilt_deg": a.rotor_tilt_deg + 5.0}),
    "cond4": ("propeller efficiency 90 %", lambda a: {"rotor_efficiency": a.rotor_efficiency * 0.90}),
}


def parse_conditions(spec: str | Iterable[str] | None) -> tuple[str, ...]:
    """Normalise a condition spec: None/"nominal" -> (), "cond1+cond3" or a list -> names.

    Raises
    ------
    ValueError
        For an unknown condition name.
    """
    if spec is None:
        return ()
    names = spec.replace(",", "+").split("+") if isinstance(spec, str) else list(spec)
    out = []
    for name in (n.strip().lower() for n in names):
        if name in ("", "nominal"):
            continue
        if name not in CONDITIONS:
            raise ValueError(f"unknown condition {name!r}; known: nominal, {', '.join(CONDITIONS)}")
        if name not in out:
            out.append(name)
    return tuple(out)


def apply_conditions(airframe: Airframe, spec: str | Iterable[str] | None) -> Airframe:
    """The perturbed plant airframe for a condition spec (see :func:`parse_conditions`)."""
    for name in parse_conditions(spec):
        airframe = dataclasses.replace(airframe, **CONDITIONS[name][1](airframe))
    return airframe
