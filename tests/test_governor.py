"""The reference governor of the paper's figure-8 (firmware_py.navigation.governor) and the planner's use of it."""

from __future__ import annotations

import math

import pytest

from firmware_py.interface.airframe import reference_airframe
from firmware_py.navigation.feasibility import FeasibilityLimits, InfeasibleTrajectoryError, check_feasibility
from firmware_py.navigation.governor import ShapedFigure8, shape_figure8
from firmware_py.navigation.trajectory import Figure8, Reference

AIRFRAME = reference_airframe()
LIMITS = FeasibilityLimits()


class _Loops(Reference):
    """The full-amplitude part of a figure-8 (the metrics' window)."""

    def __init__(self, ref: Figure8) -> None:
        self.ref = ref
        self.duration_s = ref.loops * ref.period_s

    def sample(self, t_s):
        return self.ref.sample(self.ref.ramp_s + t_s)


def _figure8(omega, cls=Figure8, *extra):
    return cls((0.0, 0.0, -2.0), 1.0, 1.0, omega, 1.0, "vertical", 0.0, 3 * 2 * math.pi / omega, *extra)


def test_a_flyable_figure8_is_left_as_it_is():
    assert shape_figure8(1.0, 1.0, 0.4, "vertical", AIRFRAME, LIMITS, 0.03) is None  # the paper mission
    assert shape_figure8(1.0, 1.0, 1.15, "horizontal", AIRFRAME, LIMITS, 0.03) is None  # not shaped
    assert shape_figure8(1.0, 1.0, 1.15, "vertical", AIRFRAME, LIMITS, 0.0) is None  # governor off


def test_the_governor_makes_the_loops_fit_the_checks_limits_with_millimetres_of_path():
    with pytest.raises(InfeasibleTrajectoryError, match="mass"):
        check_feasibility(_Loops(_figure8(1.15)), AIRFRAME, LIMITS)
    shaping = shape_figure8(1.0, 1.0, 1.15, "vertical", AIRFRAME, LIMITS, 0.03)
    assert shaping is not None and shaping.deviation_rms_m < 0.01 and shaping.deviation_max_m < 0.015
    shaped = _figure8(1.15, ShapedFigure8, shaping)
    report = check_feasibility(_Loops(shaped), AIRFRAME, LIMITS)
    assert report.upsilon_max_m <= LIMITS.travel_frac * AIRFRAME.mass_travel_m
    # the path leaves the nominal one by the deviation the governor states, at full amplitude
    nominal = _figure8(1.15)
    t = [shaped.ramp_s + k * 0.01 for k in range(int(shaped.period_s / 0.01))]
    gaps = [math.dist(shaped.sample(x).position, nominal.sample(x).position) for x in t]
    assert math.sqrt(sum(g * g for g in gaps) / len(gaps)) == pytest.approx(shaping.deviation_rms_m, rel=0.05)
    assert max(gaps) == pytest.approx(shaping.deviation_max_m, rel=0.05)


def test_the_shaped_reference_derivatives_are_consistent():
    shaping = shape_figure8(1.0, 1.0, 1.15, "vertical", AIRFRAME, LIMITS, 0.03)
    ref = _figure8(1.15, ShapedFigure8, shaping)
    h = 1e-4
    for t in (3.0, 10.0, ref.ramp_s + 1.0, ref.duration_s - 5.0):  # in the ramps and the loops
        p, pm, pp = ref.sample(t), ref.sample(t - h), ref.sample(t + h)
        for lower, upper in (("position", "velocity"), ("velocity", "acceleration"), ("acceleration", "jerk"),
                             ("jerk", "snap")):
            numeric = [(b - a) / (2 * h) for a, b in zip(getattr(pm, lower), getattr(pp, lower))]
            assert numeric == pytest.approx(list(getattr(p, upper)), abs=2e-3 * (1 + max(map(abs, numeric))))


@pytest.mark.slow  # over 1.5 s: out of the unit tier
def test_the_planner_reshapes_only_what_needs_it_and_a_refusal_names_the_largest_omega():
    from gcs.missions import MissionOptionError, check_mission, figure8_items, figure8_spec

    from firmware_py.interface.geodesy import Home
    from firmware_py.navigation.mission_plan import PlanContext, plan_mission
    from firmware_py.navigation.trajectory import TrajectoryPoint
    from firmware_py.params import all_param_defs

    params = {d.name: d.default for d in all_param_defs()}

    def figure8_of(omega):
        spec = figure8_spec(omega_rad_s=omega, ramp_s=3 * 2 * math.pi / omega)
        ctx = PlanContext(origin=Home(), params=params, airframe=AIRFRAME, home=lambda: (0.0, 0.0, -0.12))
        legs = plan_mission(figure8_items(spec), ctx, TrajectoryPoint((0.0, 0.0, -0.12)), feasibility=False)
        ref = next(leg for leg in legs if leg.name.startswith("figure-8")).build(TrajectoryPoint((0, 0, -1.5)))
        return ref.parts[-1]

    assert type(figure8_of(0.4)) is Figure8
    assert isinstance(figure8_of(1.15), ShapedFigure8)
    with pytest.raises(MissionOptionError, match=r"largest omega that passes is (0\.\d\d|1\.0\d) rad/s"):
        check_mission(figure8_items(figure8_spec(omega_rad_s=1.25, ramp_s=2 * math.pi / 1.25)), airframe=AIRFRAME)


@pytest.mark.slow
def test_the_paper_vertical_figure8_flies_at_1_15_rad_s_within_10_cm():
    from gcs.campaign.analysis import analyse
    from gcs.study.flights import ProbeConfig, Shape, probe_scenarios, reference_deviation
    from sitl.scenario import fly

    config = ProbeConfig(seeds=1)
    scenario = probe_scenarios(Shape("vertical", 1.0), 1.15, config)[0]
    row = analyse(scenario, fly(scenario), config.criteria)
    deviation = reference_deviation(Shape("vertical", 1.0), 1.15, config)
    assert row["outcome"] == "ok" and row["success"]
    assert row["rms_m"] + deviation <= 0.10 and row["stop_share"] <= 0.05
