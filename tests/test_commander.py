"""Commander mode logic, driven by hand-made estimates (no plant)."""

import math

import pytest

from firmware_py.commander import Commander, MissionLeg, Mode
from firmware_py.estimation.state import EstimatorState
from firmware_py.navigation.trajectory import Hover, TrajectoryPoint, WaypointPath
from firmware_py.params import ParamStore


def est(position=(0.0, 0.0, -0.116), velocity=(0.0, 0.0, 0.0), converged=True, healthy=True):
    return EstimatorState(0, position, velocity, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                          (0.0, 0.0), (0.0, 0.0), converged=converged, healthy=healthy)


class Follower:
    """Moves the 'vehicle' exactly along the commander's reference."""

    def __init__(self, commander):
        self.c = commander
        self.t = 0.0
        self.position = (0.0, 0.0, -0.116)
        self.velocity = (0.0, 0.0, 0.0)

    def run(self, seconds, dt=0.02, **kw):
        for _ in range(int(round(seconds / dt))):
            self.t += dt
            point, enabled = self.c.update(self.t, est(self.position, self.velocity, **kw))
            if enabled:
                # Touch down at the resting height: the ground stops the descent.
                self.position = (point.position[0], point.position[1], min(point.position[2], -0.116))
                self.velocity = point.velocity if point.position[2] < -0.116 else (0.0, 0.0, 0.0)
        return self.c.mode


def airborne(params, altitude_m=1.0, climb_s=8.0):
    """A commander and its follower, armed and holding ``altitude_m`` above home."""
    c = Commander(params)
    f = Follower(c)
    f.run(0.1)
    assert c.arm()
    assert c.takeoff(altitude_m)
    f.run(climb_s)
    return c, f


@pytest.fixture
def params():
    return ParamStore()


def test_arming_checks(params):
    c = Commander(params)
    assert not c.arm()  # no estimate yet
    c.update(0.0, est(converged=False))
    result = c.arm()
    assert not result and "not converged" in result.reason
    c.update(0.1, est(healthy=False))
    assert "unhealthy" in c.arm().reason
    c.update(0.2, est())
    assert c.arm() and c.mode is Mode.IDLE
    assert c.arm().reason == "already armed"
    assert c.home_ned_m == (0.0, 0.0, -0.116)
    c2 = Commander(params)
    assert c2.arm(force=True) and c2.armed


def test_arming_sets_home_to_the_current_position_unless_home_was_given(params):
    """As PX4: home is (re)set at arming, so a take-off starts at home's height however long it waited."""
    c = Commander(params)
    c.update(0.0, est(position=(0.0, 0.0, -0.116)))
    assert c.set_home((0.0, 0.0, -0.116), manual=False)  # the first converged estimate (the service's)
    c.update(600.0, est(position=(0.3, -0.2, -0.9)))  # the estimate moved while the vehicle waited
    assert c.arm() and c.home_ned_m == (0.3, -0.2, -0.9)
    assert c.takeoff(1.5) and c.reference.end.position[2] == pytest.approx(-0.9 - 1.5)
    c.disarm(force=True)
    assert c.set_home((5.0, 5.0, -3.0))  # a given position (DO_SET_HOME with coordinates): kept at arming
    c.update(601.0, est(position=(0.3, -0.2, -1.0)))
    assert c.arm() and c.home_ned_m == (5.0, 5.0, -3.0) and c.home_manual
    c.disarm(force=True)
    assert c.set_home((0.3, -0.2, -1.0), manual=False)  # "use the current position": not a given one
    c.update(602.0, est(position=(0.3, -0.2, -1.1)))
    assert c.arm() and c.home_ned_m == (0.3, -0.2, -1.1)


def test_takeoff_hold_land_disarm(params):
    c = Commander(params)
    f = Follower(c)
    f.run(0.1)
    assert c.arm()
    assert not c.land()  # not flying
    assert c.takeoff(2.0)
    assert c.takeoff(2.0).reason == "already taking off"  # idempotent under retries
    assert f.run(15.0) is Mode.HOLD
    assert f.position[2] == pytest.approx(-0.116 - 2.0, abs=1e-6)
    assert not c.disarm()  # in flight
    assert c.land()
    f.run(20.0)
    assert c.mode is Mode.DISARMED and c.landed
    texts = [e.text for e in c.pop_events()]
    assert "take-off complete" in texts and "landing detected" in texts and "disarmed (landed)" in texts


def test_takeoff_default_and_bad_altitude(params):
    c = Commander(params)
    f = Follower(c)
    f.run(0.1)
    c.arm()
    assert not c.takeoff(-3.0)
    assert not c.takeoff(math.inf)
    assert c.takeoff(math.nan)  # NaN: the MIS_TAKEOFF_ALT default
    f.run(15.0)
    assert f.position[2] == pytest.approx(-0.116 - params["MIS_TAKEOFF_ALT"], abs=1e-6)


@pytest.mark.parametrize("action, mode", [(1, Mode.HOLD), (2, Mode.RETURN), (3, Mode.LAND)])
def test_link_loss_action(params, action, mode):
    params.set("NAV_DLL_ACT", action)
    c = Commander(params)
    f = Follower(c)
    f.run(0.1)
    c.arm()
    c.takeoff(2.0)
    f.run(10.0)
    path = WaypointPath([f.position, (5.0, 0.0, f.position[2])], 1.0, 0.5)
    c.set_mission([MissionLeg(0, "out", lambda start: path)])
    c.start_mission()
    f.run(2.0)
    c.report_link_lost()
    assert c.mode is mode
    assert any("link lost" in e.text for e in c.pop_events())


def test_return_to_launch_comes_home_and_lands(params):
    c, f = airborne(params)
    c.set_mission([MissionLeg(0, "away", lambda s: WaypointPath([s.position, (4.0, 3.0, s.position[2])], 1.0, 0.5))])
    c.start_mission()
    f.run(15.0)
    assert c.return_to_launch()
    f.run(60.0)
    assert c.mode is Mode.DISARMED
    assert math.hypot(f.position[0], f.position[1]) < 1e-6


def test_geofence_and_battery_failsafes(params):
    params.set("GF_MAX_VER_DIST", 3.0)
    params.set("GF_ACTION", 3)
    c = Commander(params)
    f = Follower(c)
    f.run(0.1)
    c.arm()
    c.takeoff(5.0)
    for _ in range(40):
        if f.run(0.5) is Mode.LAND:
            break
    assert c.mode is Mode.LAND
    assert 3.0 < -0.116 - f.position[2] < 3.2  # the breach is caught at once
    assert any("ceiling" in e.text for e in c.pop_events())
    c2 = Commander(params)
    f2 = Follower(c2)
    f2.run(0.1)
    c2.arm()
    c2.takeoff(1.0)
    f2.run(8.0)
    c2.report_battery(0.12)
    assert c2.mode is Mode.RETURN
    c2.report_battery(0.05)
    assert c2.mode is Mode.LAND


def test_estimator_failure_lands(params):
    c, f = airborne(params)
    f.run(0.1, healthy=False)
    assert c.mode is Mode.LAND


def test_offboard_needs_setpoints_and_falls_back_to_hold(params):
    c, f = airborne(params)
    assert not c.start_offboard()  # no set-point yet
    target = TrajectoryPoint((1.0, 0.0, -1.2))
    assert c.set_offboard_point(target)
    assert c.start_offboard() and c.mode is Mode.OFFBOARD
    peak = 0.0
    for _ in range(40):  # keep streaming the same position set-point for 8 s
        c.set_offboard_point(target)
        f.run(0.2)
        peak = max(peak, f.position[0])
    assert f.position == pytest.approx((1.0, 0.0, -1.2), abs=1e-9)
    assert peak <= 1.0 + 1e-9  # a position step is flown along a smooth path, without overshoot
    f.run(1.0)  # set-points stopped for more than COM_OF_LOSS_T
    assert c.mode is Mode.HOLD
    assert not c.set_offboard_point(TrajectoryPoint((math.nan, 0.0, 0.0)))


def test_mission_legs_run_in_order_and_refused_leg_holds(params):
    c, f = airborne(params)
    legs = [MissionLeg(0, "a", lambda s: WaypointPath([s.position, (1.0, 0.0, s.position[2])], 1.0, 0.5)),
            MissionLeg(1, "b", lambda s: Hover(s.position, duration_s=1.0)),
            MissionLeg(2, "bad", lambda s: Hover((math.nan, 0.0, 0.0)))]
    assert c.set_mission(legs)
    assert c.start_mission()
    assert not c.set_mission([])  # not while running
    f.run(10.0)
    assert c.reached == [0, 1]
    assert c.mode is Mode.HOLD
    assert any("refused" in e.text for e in c.pop_events())
