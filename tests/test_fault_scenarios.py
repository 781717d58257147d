"""Scheduled faults: in scenarios (campaigns) and on the command line; the same fault at the same time gives
the same flight, bit for bit, in one process and in two."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_scenario import SHORT, _items, _same_record

from firmware_py.interface.flight_record import FAILSAFE_BITS, load_record
from firmware_py.interface.ids import EXIT_USAGE
from firmware_py.interface.scenario import Scenario
from gcs.missions import takeoff_land_items
from sitl.scenario import fly
from sitl.vehicle_main import read_trajectory

ROOT = Path(__file__).resolve().parent.parent

#: SHORT with a longer hold (take off to 1 m, hold 4 s, land) and a fault during the hold.
HOLD = {**SHORT, "mission": _items(takeoff_land_items(1.0, 4.0)), "timeouts": {"vehicle_s": 40.0}}


def _with(*faults) -> dict:
    return {**HOLD, "faults": [dict(f) for f in faults]}


@pytest.mark.slow
def test_a_scheduled_servo_fault_lands_the_vehicle_and_is_recorded():
    rec = fly(_with({"at_s": 7.0, "unit": "servo", "type": "stuck", "instance": 1}))
    c = rec.columns
    assert int(np.bitwise_or.reduce(c["failsafes"].astype(np.int64))) & FAILSAFE_BITS["servo1"]
    assert c["armed"][-1] == 0.0 and rec.ended_by in ("autopilot", "duration")
    again = fly(_with({"at_s": 7.0, "unit": "servo", "type": "stuck", "instance": 1}))
    assert _same_record(rec, again) == []


def test_faults_a_scenario_flight_cannot_have_are_refused():
    from firmware_py.interface.scenario import ScenarioError
    from sitl.scenario import check

    with pytest.raises(ScenarioError, match=r"faults\[0\].unit: a scenario flight has no ground-station links"):
        check(_with({"at_s": 6.0, "unit": "link", "type": "off"}))


@pytest.mark.slow
def test_battery_faults_act_in_a_scenario_through_its_battery_monitor():
    rec = fly(_with({"at_s": 6.0, "unit": "battery", "type": "wrong"}))
    mask = int(np.bitwise_or.reduce(rec.columns["failsafes"].astype(np.int64)))
    assert mask & FAILSAFE_BITS["battery-critical"]


@pytest.mark.slow
def test_a_terminated_flight_goes_on_until_the_vehicle_is_down():
    rec = fly(_with({"at_s": 6.5, "unit": "motor", "type": "off", "instance": 1}))
    assert rec.ended_by == "vehicle" and rec.reason.startswith("crash: hit the ground"), rec.reason


@pytest.mark.process
def test_two_programs_fly_a_fault_scenario_bit_for_bit_as_one_process(tmp_path):
    scenario = _with({"at_s": 6.5, "unit": "servo", "type": "limp", "instance": 2, "params": {"SIM_SRV_FRIC": 0.05}},
                     {"at_s": 7.0, "unit": "gps", "type": "off"})
    path = Scenario.from_dict(scenario).save(tmp_path / "s.json")
    run = subprocess.run([sys.executable, "-m", "sitl.sitl_main", "--scenario", str(path), "--record",
                          str(tmp_path / "two"), "--speedup", "0", "-i", "38"], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    assert _same_record(load_record(tmp_path / "two"), fly(scenario)) == []


_FLIGHT = ["--sensors", "mocap", "--seed", "3", "--script", "takeoff-hover-land", "--speedup", "0",
           "--fault", "servo2:stuck@6", "--fault", "mag:garbage@5", "--fault", "battery:off@5.5",
           "--sim-param", "SIM_SRV_SLOW=4"]


@pytest.mark.process
def test_command_line_faults_give_the_same_flight_in_one_process_and_in_two(tmp_path):
    two = subprocess.run([sys.executable, "-m", "sitl.sitl_main", *_FLIGHT, "-i", "39", "--log",
                          str(tmp_path / "two.traj"), "--no-gcs"], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert two.returncode == 0, two.stderr[-3000:]
    assert "servo2:stuck injected" in two.stderr and "servo 2 (upsilon masses) not following" in two.stderr
    one = subprocess.run([sys.executable, "-m", "sitl.sitl_main", *_FLIGHT, "--inprocess", "--log",
                          str(tmp_path / "one.traj"), "--no-gcs"], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert one.returncode == 0, one.stderr[-3000:]
    a, b = read_trajectory(tmp_path / "two.traj"), read_trajectory(tmp_path / "one.traj")
    assert a.shape == b.shape and np.array_equal(a.view(np.uint64), b.view(np.uint64))


@pytest.mark.process
@pytest.mark.parametrize("program, argv, words", [
    ("sitl.sitl_main", ["--fault", "servo3:stuck@1"], "servo has no instance 3"),
    ("sitl.sitl_main", ["--fault", "gps:off"], "needs a time"),
    ("sitl.vehicle_main", ["--fault", "warp:off@1"], "unknown failure unit"),
    ("sitl.vehicle_main", ["--sim-param", "SIM_MOT_DEG=3"], "share"),
    ("firmware_py.autopilot_main", ["--fault", "link:slow@1"], "does not support"),
    # a scenario lists its own faults: each program refuses the options beside it
    ("sitl.sitl_main", ["--scenario", "run.json", "--sim-param", "SIM_SRV_FRIC=0.2"], "drop --sim-param"),
    ("sitl.vehicle_main", ["--scenario", "run.json", "--fault", "gps:off@1"], "drop --fault"),
    ("firmware_py.autopilot_main", ["--scenario", "run.json", "--fault", "battery:off@1"], "drop --fault"),
])
def test_bad_command_line_faults_are_refused_before_flying(program, argv, words):
    run = subprocess.run([sys.executable, "-m", program, *argv], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert run.returncode == EXIT_USAGE
    assert words in run.stderr
