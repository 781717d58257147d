"""Figure-8 probes for the envelope and design studies: scenarios, verdicts, predictions, ceilings.

A *shape* is a figure-8 plane and amplitude (``A1 = A2 = A``); a *probe* is that shape at one
ω, flown as several seeded closed-loop scenarios (:func:`probe_scenarios`) in light turbulence
on the campaign engine. The probe passes when every seed does (:func:`probe_verdict`): outcome
``ok`` (no flip, ground strike, failsafe, timeout or refusal), RMS error within the bound, a mass
on its stop and a rotor at a speed limit each for at most a share of the window.

Beside the flights, pure functions of the airframe:

* :func:`checker_max_omega`: the largest ω whose mission the autopilot's pre-flight
  feasibility check (:mod:`firmware_py.navigation.feasibility`, through the planner the
  ground station uses, :func:`gcs.missions.check_mission`) accepts;
* :func:`thrust_ceiling`: the ω at which the collective thrust of a vertical figure-8 reaches
  zero at its top, ``sqrt(g / 4 A)`` (the vertical acceleration ``4 A ω²`` equals g);
* :func:`travel_ceiling`: the largest ω whose exact tracking keeps the mass displacement the
  flatness model asks for (servo-lag compensation included) inside the full travel, thrust
  positive: the torque limit ``T · μ/2 · travel``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

from firmware_py.interface.airframe import Airframe
from firmware_py.interface.scenario import Scenario, Timeouts, Window

__all__ = ["OPEN_MARGINS", "ProbeConfig", "Shape", "SHAPES", "checker_max_omega", "probe_scenarios", "probe_verdict",
           "reference_deviation", "thrust_ceiling", "travel_ceiling"]

#: Light turbulence (the campaign's default): sigma north, east, down (m/s) and length scale (m).
LIGHT_TURBULENCE = {"turbulence_sigma_ned_m_s": [0.3, 0.3, 0.15], "turbulence_length_m": 20.0}


@dataclass(frozen=True)
class Shape:
    """A figure-8 shape: its plane and amplitude (both axes, m)."""

    plane: str
    amplitude_m: float

    @property
    def name(self) -> str:
        """``vertical-A1``, ``horizontal-A0.5`` ..."""
        return f"{self.plane}-A{self.amplitude_m:g}"

    @property
    def centre_altitude_m(self) -> float:
        """Centre height: 1.5 m (the paper's), higher for a vertical figure-8 that would dip below 0.5 m."""
        return max(1.5, self.amplitude_m + 0.5) if self.plane == "vertical" else 1.5


#: The envelope's shapes: vertical (the paper's plane) and horizontal, A = 0.5, 1 and 2 m.
SHAPES = tuple(Shape(plane, a) for plane in ("vertical", "horizontal") for a in (0.5, 1.0, 2.0))


@dataclass(frozen=True)
class ProbeConfig:
    """How one probe is flown and judged.

    Attributes
    ----------
    seeds : int
        Seeded flights per probe (turbulence and sensor noise); the probe passes if all do.
    seed : int
        Study seed: flight ``k`` of every probe has the seed ``run_seed(seed, k)`` (the same
        turbulence at every ω, so that the verdicts change with ω only).
    loops : int
        Full-amplitude loops measured.
    ramp_periods : float
        Amplitude ramp-in and ramp-out, in periods (the autopilot's default is 3).
    max_rms_m, max_stop_share, max_saturation_share : float
        The failure criteria.
    turbulence : bool
        Light turbulence (:data:`LIGHT_TURBULENCE`) or calm air.
    controller : str
        ``lqr`` or ``paper`` (the authors' controller).
    airframe : dict
        Design overrides of the reference airframe (the autopilot designs its gains from them).
    params : dict
        Autopilot parameters.
    """

    seeds: int = 3
    seed: int = 1
    loops: int = 1
    ramp_periods: float = 3.0
    max_rms_m: float = 0.10
    max_stop_share: float = 0.05
    max_saturation_share: float = 0.05
    turbulence: bool = True
    controller: str = "lqr"
    airframe: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)

    @property
    def criteria(self) -> dict[str, float]:
        """The campaign engine's success criteria."""
        return {"max_rms_m": self.max_rms_m, "max_stop_share": self.max_stop_share,
                "max_saturation_share": self.max_saturation_share}

    def canonical(self) -> dict[str, Any]:
        """Plain values (a study folder's identity)."""
        return dataclasses.asdict(self)


def _figure8(shape: Shape, omega_rad_s: float, config: ProbeConfig):
    from ..missions import figure8_spec

    return figure8_spec(plane=shape.plane, amplitude_lateral_m=shape.amplitude_m, amplitude_second_m=shape.amplitude_m,
                        omega_rad_s=omega_rad_s, loops=config.loops, heading_deg=None,
                        centre_altitude_m=shape.centre_altitude_m,
                        ramp_s=config.ramp_periods * 2.0 * math.pi / omega_rad_s)


def probe_scenarios(shape: Shape, omega_rad_s: float, config: ProbeConfig) -> list[Scenario]:
    """The seeded scenarios of one probe (flown whatever the feasibility check says of them).

    Raises
    ------
    gcs.missions.MissionOptionError
        If the figure-8 cannot be built (it would dip below the lowest altitude, ...).
    firmware_py.interface.scenario.ScenarioError
        For bad airframe overrides.
    """
    from ..campaign.sampling import run_seed
    from ..campaign.spec import scenario_items
    from ..missions import MAV_CMD_MMC_FIGURE8, figure8_items, figure8_timing, planned_duration_s

    fig = _figure8(shape, omega_rad_s, config)
    items = figure8_items(fig)
    seq = next(i.seq for i in items if i.command == MAV_CMD_MMC_FIGURE8)
    ramp_s, steady_s, _ = figure8_timing(fig)
    base = Scenario(airframe=dict(config.airframe), params=dict(config.params))
    design = base.design_airframe()
    planned = planned_duration_s(items, config.params, design)
    vehicle_s = math.ceil(planned + 40.0)
    wind = dict(LIGHT_TURBULENCE) if config.turbulence else {}
    out = []
    for k in range(config.seeds):
        out.append(Scenario.from_dict({
            "seed": run_seed(config.seed, k), "airframe": dict(config.airframe), "params": dict(config.params),
            "wind": wind, "sensors": {"preset": "mocap"},
            "controller": config.controller,
            "mission": scenario_items(items),
            "mission_checked": True,  # flown whatever the check says: the envelope compares the two
            "window": dataclasses.asdict(Window(seq, None, ramp_s, steady_s)),
            "timeouts": dataclasses.asdict(Timeouts(vehicle_s, max(120.0, 4.0 * vehicle_s))),
        }))
    return out


def probe_verdict(rows: Sequence[Mapping[str, Any]], max_rms_m: float | None = None) -> bool:
    """A probe passes when every one of its flights is a success (outcome ok, within the criteria).

    With ``max_rms_m``, the RMS error against the flown reference plus the reference's RMS
    deviation from the nominal curve (``reference_deviation_m``, the governor's) must stay
    within it too: a bound on the error against the nominal figure-8.
    """
    def ok(r: Mapping[str, Any]) -> bool:
        if not r.get("success"):
            return False
        if max_rms_m is None:
            return True
        rms, dev = r.get("rms_m"), r.get("reference_deviation_m") or 0.0
        return rms is not None and math.isfinite(rms) and rms + dev <= max_rms_m

    return bool(rows) and all(ok(r) for r in rows)


def reference_deviation(shape: Shape, omega_rad_s: float, config: ProbeConfig) -> float:
    """RMS deviation (m) of the reference the autopilot flies from the nominal figure-8 (its governor's; 0: none)."""
    from firmware_py.interface.scenario import Scenario
    from firmware_py.navigation.mission_plan import FeasibilityLimits, shape_figure8
    from firmware_py.params import param_defaults

    values = {**param_defaults(), **config.params}
    airframe = Scenario(airframe=dict(config.airframe)).design_airframe()
    shaping = shape_figure8(shape.amplitude_m, shape.amplitude_m, omega_rad_s, shape.plane, airframe,
                            FeasibilityLimits.from_params(values), float(values["FEAS_SHAPE_DEV"]))
    return 0.0 if shaping is None else shaping.deviation_rms_m


# ---------------------------------------------------------------------------------- predictions
def _largest(passes, low: float, high: float, tolerance: float, start: float = 0.6) -> float | None:
    from .bisection import bisect_threshold

    return bisect_threshold(passes, min(max(start, low), high), tolerance, low, high, growth=1.25).answer


def _accepted(shape: Shape, omega: float, config: ProbeConfig, airframe: Airframe, params: Mapping) -> bool:
    from ..missions import MissionOptionError, check_mission, figure8_items

    try:
        check_mission(figure8_items(_figure8(shape, omega, config)), params=params, airframe=airframe, hint=False)
    except MissionOptionError:
        return False
    return True


def checker_max_omega(shape: Shape, airframe: Airframe, config: ProbeConfig | None = None, low: float = 0.1,
                      high: float = 6.0, tolerance: float = 0.01) -> float | None:
    """The largest ω (to ``tolerance``) whose mission the autopilot's pre-flight check accepts.

    The mission is the probe's (:func:`probe_scenarios`), planned by the autopilot's planner
    with its feasibility check and the ``FEAS_*`` margins of ``config.params`` (defaults
    otherwise). None if it refuses even ``low``.
    """
    config = config or ProbeConfig()
    return _largest(lambda w: _accepted(shape, w, config, airframe, config.params), low, high, tolerance)


def thrust_ceiling(shape: Shape, gravity_m_s2: float = 9.80665) -> float | None:
    """ω at which the thrust of a vertical figure-8 reaches zero at its top, sqrt(g / 4 A) (None: horizontal)."""
    if shape.plane != "vertical" or shape.amplitude_m <= 0.0:
        return None
    return math.sqrt(gravity_m_s2 / (4.0 * shape.amplitude_m))


#: The feasibility margins opened as far as the parameters allow (full travel, full thrust range, 1.5 rad of
#: tilt), and exact tracking (no reference governor).
OPEN_MARGINS = {"FEAS_THR_MIN": 0.0, "FEAS_THR_MAX": 1.0, "FEAS_TILT_MAX": 1.5, "FEAS_TRAVEL": 1.0, "FEAS_SLEW": 1.0,
                "FEAS_YAW": 1.0, "FEAS_SHAPE_DEV": 0.0}


def travel_ceiling(shape: Shape, airframe: Airframe, config: ProbeConfig | None = None, low: float = 0.1,
                   high: float = 6.0, tolerance: float = 0.01) -> float | None:
    """The largest ω whose exact tracking keeps the masses inside their full travel, thrust positive.

    The pre-flight check with every margin opened (:data:`OPEN_MARGINS`) and no servo slew
    limit: what binds is the mass displacement the flatness model asks for (servo-lag
    compensation included) against the full travel, the torque limit ``T · μ/2 · travel``.
    """
    config = config or ProbeConfig()
    free = dataclasses.replace(airframe, servo_slew_m_s=0.0)
    params = {**config.params, **OPEN_MARGINS}
    return _largest(lambda w: _accepted(shape, w, config, free, params), low, high, tolerance)
