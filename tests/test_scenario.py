"""Scenarios: the run description both ends read, its record, and the same flight in-process and as two programs."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from firmware_py.interface.flight_record import (
    AUTOPILOT_COLUMNS, VEHICLE_COLUMNS, ColumnLog, FlightRecord, RecordError, failsafe_mask, failsafe_names,
    load_record, record_paths, save_record,
)
from firmware_py.interface.ids import EXIT_USAGE
from firmware_py.interface.scenario import ITEM_FIELDS, Scenario, ScenarioError
from gcs.missions import takeoff_land_items
from sitl.plant import Plant
from sitl.scenario import build_vehicle, check, fly, sensor_config
from sitl.sensors import preset

ROOT = Path(__file__).resolve().parent.parent


def _items(items) -> list[dict]:
    return [{k: (None if isinstance(getattr(i, k), float) and math.isnan(getattr(i, k)) else getattr(i, k))
             for k in ITEM_FIELDS} for i in items]


#: A short flight: take off to 1 m, hold 1 s, land (about 9 s of vehicle time).
SHORT = {
    "seed": 3, "sensors": {"preset": "mocap"}, "plant": {"body_mass_kg": 1.05},
    "wind": {"turbulence_sigma_ned_m_s": [0.2, 0.2, 0.1], "turbulence_length_m": 10.0},
    "params": {"MPC_TKO_SPEED": 1.5, "MPC_LAND_SPEED": 1.0, "COM_DISARM_LAND": 0.5},
    "mission": _items(takeoff_land_items(1.0, 1.0)), "mission_checked": True,
    "window": {"from_item": 1, "to_item": 2}, "timeouts": {"vehicle_s": 40.0},
}


def _same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and np.array_equal(a.view(np.uint64), b.view(np.uint64))


def _same_record(a: FlightRecord, b: FlightRecord) -> list[str]:
    """The columns that differ (bit for bit), plus "end" if the runs ended differently."""
    bad = [k for k in (*VEHICLE_COLUMNS, *AUTOPILOT_COLUMNS) if not _same_bits(a.columns[k], b.columns[k])]
    return bad + (["end"] if (a.ended_by, a.reason, a.ok) != (b.ended_by, b.reason, b.ok) else [])


# ---------------------------------------------------------------------------------- the description
def test_a_scenario_survives_its_json_form():
    s = Scenario.from_dict({**SHORT, "disturbance": {"time_s": 5.0, "roll_deg": 3.0},
                            "faults": [{"at_s": 1.0, "unit": "servo", "type": "stuck", "instance": 2}]})
    again = Scenario.from_json(s.to_json())
    assert again == s and again.to_json() == s.to_json()
    assert math.isnan(s.mission[0][8])  # the take-off's yaw is NaN, null in JSON
    assert json.loads(s.to_json())["mission"][0]["param4"] is None
    assert s.plant_airframe().body_mass_kg == 1.05 and s.design_airframe().body_mass_kg != 1.05


@pytest.mark.parametrize("change, words", [
    ({"sead": 1}, "unknown key(s) sead"),
    ({"seed": -1}, "scenario.seed"),
    ({"plant": {"body_mass_kg": -1.0}}, "scenario.plant"),
    ({"plant": {"mass_kg": 1.0}}, "scenario.plant.mass_kg: not an airframe field"),
    ({"conditions": ["cond9"]}, "unknown condition"),
    ({"controller": "pid"}, "scenario.controller"),
    ({"wind": {"mean_ned_m_s": [1, 2]}}, "scenario.wind.mean_ned_m_s"),
    ({"wind": {"gusts": [{"start_s": 1.0}]}}, "scenario.wind.gusts[0].duration_s is missing"),
    ({"sensors": {"noise_scale": {"lidar": 2}}}, "scenario.sensors.noise_scale.lidar"),
    ({"timeouts": {"vehicle_s": float("inf")}}, "scenario.timeouts.vehicle_s"),
    ({"mission": [{"seq": 1}]}, "scenario.mission[0]: missing"),
    ({"faults": [{"unit": "gps", "type": "off"}]}, "scenario.faults[0].at_s is missing"),
    ({"version": 7}, "scenario.version"),
])
def test_a_bad_scenario_is_refused_naming_the_field(change, words):
    with pytest.raises(ScenarioError, match=None) as info:
        Scenario.from_dict({**SHORT, **change})
    assert words in str(info.value)


def test_the_vehicle_refuses_what_it_cannot_simulate():
    with pytest.raises(ScenarioError, match="sensors.preset"):
        check({**SHORT, "sensors": {"preset": "lidar"}})
    with pytest.raises(ScenarioError, match=r"faults\[0\]: servo has no instance 3"):
        check({**SHORT, "faults": [{"at_s": 1.0, "unit": "servo", "type": "stuck", "instance": 3}]})
    with pytest.raises(ScenarioError, match=r"faults\[1\]: unknown failure unit 'lidar'"):
        check({**SHORT, "faults": [{"at_s": 1.0, "unit": "gps", "type": "off"}, {"at_s": 2.0, "unit": "lidar",
                                                                                "type": "off"}]})
    with pytest.raises(ScenarioError, match=r"faults\[0\]: unknown simulator parameter 'SIM_X'"):
        check({**SHORT, "faults": [{"at_s": 1.0, "unit": "servo", "type": "off", "params": {"SIM_X": 1.0}}]})
    assert check({**SHORT, "faults": [{"at_s": 1.0, "unit": "servo", "type": "limp", "instance": 2,
                                       "params": {"SIM_SRV_FRIC": 0.2}}]})


def test_noise_scales_multiply_each_group_and_all():
    spec = Scenario.from_dict({"sensors": {"preset": "mocap_gps", "noise_scale": {"gyro": 2.0, "all": 0.5,
                                                                                   "gnss": 4.0}}}).sensors
    base, scaled = preset("mocap_gps"), sensor_config(spec)
    assert scaled.gyro_noise_rad_s_rthz == pytest.approx(base.gyro_noise_rad_s_rthz * 1.0)
    assert scaled.accel_bias_std_m_s2 == pytest.approx(base.accel_bias_std_m_s2 * 0.5)
    assert scaled.gnss.walk_h_m == pytest.approx(base.gnss.walk_h_m * 2.0)
    assert scaled.pose.position_noise_m == pytest.approx(base.pose.position_noise_m * 0.5)
    assert scaled.gnss.rate_hz == base.gnss.rate_hz  # rates and latencies are not noise


def test_a_disturbance_changes_velocity_and_attitude_only():
    plant = Plant(on_ground=False, position_ned_m=(0.0, 0.0, -2.0))
    before = plant.truth
    after = plant.disturb((0.5, 0.0, -0.2), math.radians(10.0), 0.0)
    assert after.velocity_ned_m_s[0] == pytest.approx(before.velocity_ned_m_s[0] + 0.5, abs=1e-6)
    assert after.euler_rad[0] == pytest.approx(math.radians(10.0), abs=1e-9)
    assert after.cog_position_ned_m == pytest.approx(before.cog_position_ned_m, abs=1e-12)


def test_the_record_halves_join_and_refuse_misaligned_frames(tmp_path):
    v, a = ColumnLog(VEHICLE_COLUMNS), ColumnLog(AUTOPILOT_COLUMNS)
    for k in range(3):
        v.extend((k * 0.004, *range(1, len(VEHICLE_COLUMNS))))
        a.extend((k * 0.004, *range(1, len(AUTOPILOT_COLUMNS))))
    a.extend((3 * 0.004, *range(1, len(AUTOPILOT_COLUMNS))))  # the autopilot stepped one frame more
    rec = FlightRecord.join(v.arrays(), a.arrays(), ended_by="aborted", reason="x")
    assert rec.frames == 3
    vpath, apath = record_paths(tmp_path / "r")
    v.save(vpath, {"ended_by": "aborted"})
    a.save(apath, {"finish_reason": "gave up: because", "finish_ok": False})
    back = load_record(tmp_path / "r")
    assert back.reason == "gave up: because" and back.frames == 3
    shifted = a.arrays()
    shifted["ap_time_s"] = shifted["ap_time_s"] + 0.004
    with pytest.raises(RecordError, match="disagree at row 0"):
        FlightRecord.join(v.arrays(), shifted, ended_by="duration")
    assert failsafe_names(failsafe_mask({"link", "estimator", "servo"})) == ["link", "estimator", "other"]


# ---------------------------------------------------------------------------------- flights
@pytest.fixture(scope="module")
def short_flight() -> FlightRecord:
    return fly(SHORT)


@pytest.mark.slow
def test_a_scenario_flies_its_mission_and_records_both_halves(short_flight):
    rec = short_flight
    assert (rec.ended_by, rec.ok) == ("autopilot", True) and "scenario complete" in rec.reason
    c = rec.columns
    assert rec.frames == len(c["ref_x_m"]) and rec.frames > 1500
    assert np.nanmax(-c["truth_z_m"]) > 0.9  # it flew to 1 m
    assert c["armed"][-1] == 0.0 and c["mode"][-1] == 0.0  # landed and disarmed
    assert set(np.unique(c["mission_seq"])) == {-1.0, 0.0, 1.0, 2.0}
    assert c["failsafes"].max() == 0.0


@pytest.mark.slow
def test_the_same_scenario_flies_the_same_flight(short_flight):
    assert _same_record(fly(SHORT), short_flight) == []
    other = fly({**SHORT, "seed": 4})
    assert not _same_bits(other.columns["truth_x_m"][:1500], short_flight.columns["truth_x_m"][:1500])


@pytest.mark.slow
def test_the_vehicle_ends_a_lost_flight():
    flipped = fly({**SHORT, "disturbance": {"time_s": 5.0, "roll_deg": 150.0}})
    assert flipped.ended_by == "vehicle" and flipped.reason.startswith("flip: tilted past 90 deg at t=5.0")
    crashed = fly({**SHORT, "disturbance": {"time_s": 5.0, "velocity_ned_m_s": [0.0, 0.0, 6.0]}})
    assert crashed.ended_by == "vehicle" and crashed.reason.startswith("crash: hit the ground")
    slow = fly({**SHORT, "timeouts": {"vehicle_s": 40.0, "wall_s": 0.05}})
    assert slow.ended_by == "vehicle" and slow.reason.startswith("timeout: wall clock 0.05 s")
    assert fly({**SHORT, "timeouts": {"vehicle_s": 4.0}}).ended_by == "duration"


@pytest.mark.slow
def test_a_mission_the_planner_refuses_ends_the_run_with_its_reason():
    mission = _items(takeoff_land_items(1.0, 1.0))
    mission[0]["z"] = -500.0  # 500 m up: above the geofence ceiling
    rec = fly({**SHORT, "mission": mission})
    assert (rec.ended_by, rec.ok) == ("aborted", False) and rec.reason.startswith("mission refused: item 0")


def test_an_unbuildable_scenario_raises_before_flying():
    with pytest.raises(ValueError, match="scenario.params.NO_SUCH"):
        fly({**SHORT, "params": {"NO_SUCH": 1.0}})
    with pytest.raises(ScenarioError, match="scenario.plant"):
        build_vehicle({**SHORT, "plant": {"mass_travel_m": 4.0}})


@pytest.mark.process
def test_two_programs_fly_the_scenario_bit_for_bit_as_one_process(short_flight, tmp_path):
    path = Scenario.from_dict(SHORT).save(tmp_path / "s.json")
    run = subprocess.run([sys.executable, "-m", "sitl.sitl_main", "--scenario", str(path), "--record",
                          str(tmp_path / "two"), "--speedup", "0", "-i", "37"], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    assert _same_record(load_record(tmp_path / "two"), short_flight) == []
    one = subprocess.run([sys.executable, "-m", "sitl.sitl_main", "--inprocess", "--scenario", str(path),
                          "--record", str(tmp_path / "one")], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert one.returncode == 0, one.stderr[-2000:]
    assert _same_record(load_record(tmp_path / "one"), short_flight) == []


def test_a_saved_record_reads_back_equal(short_flight, tmp_path):
    save_record(short_flight, tmp_path / "r")
    back = load_record(tmp_path / "r")
    assert _same_record(back, short_flight) == []
    bad = dataclasses.replace(short_flight, ended_by="exception", reason="ZeroDivisionError: x")
    save_record(bad, tmp_path / "e")
    assert (load_record(tmp_path / "e").ended_by, load_record(tmp_path / "e").reason) == ("exception",
                                                                                           "ZeroDivisionError: x")


@pytest.mark.process
@pytest.mark.parametrize("program, extra", [
    ("sitl.sitl_main", ["--condition", "cond1"]),
    ("sitl.vehicle_main", ["--airframe", "x.toml"]),
    ("firmware_py.autopilot_main", ["--controller", "paper"]),
    ("sitl.sitl_main", []),
])
def test_options_a_scenario_describes_are_refused_next_to_it(program, extra, tmp_path):
    path = Scenario.from_dict(SHORT).save(tmp_path / "s.json")
    argv = ["--scenario", str(path), *extra] if extra else ["--record", str(tmp_path / "r")]
    run = subprocess.run([sys.executable, "-m", program, *argv], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert run.returncode == EXIT_USAGE
    assert ("--scenario describes the run" in run.stderr) if extra else ("--record needs --scenario" in run.stderr)
