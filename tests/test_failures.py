"""Failure injection on the links (MAV_CMD_INJECT_FAILURE), forwarding to the vehicle, detection and response."""

from __future__ import annotations

import pytest
from support.faults import fault_flight
from support.gcs_harness import make_vehicle, param_store, send_command

from firmware_py.autopilot import Autopilot
from firmware_py.failure_detection import one_rotor_verdict
from firmware_py.hil_link import FlightSoftware
from firmware_py.interface.airframe import reference_airframe
from firmware_py.interface.faults import Fault, command_params
from firmware_py.interface.framing import DatagramParser, LinkStats, Packer
from firmware_py.interface.hil_codec import ActuatorScale, failure_message
from firmware_py.interface.ids import ID_COMMAND_LONG
from firmware_py.mavlink.dialect import mavlink
from sitl.faults import FaultModel, install
from sitl.plant import Plant
from sitl.sensors import SensorSuite, preset
from sitl.vehicle_main import InProcessPeer, VehicleSim

INJECT = mavlink.MAV_CMD_INJECT_FAILURE


@pytest.fixture
def vehicle():
    v = make_vehicle(clients=("gcs",))
    yield v
    v.close()


def _statustexts(client, since=0):
    return ["".join(m.text for m in client.of_type("STATUSTEXT", since))]


def test_disabled_by_default_and_denied_with_a_reason(vehicle):
    gcs = vehicle.clients["gcs"]
    assert vehicle.autopilot.params["SYS_FAILURE_EN"] == 0
    ack = send_command(vehicle, gcs, INJECT, 4, 1, 0)
    assert ack.result == mavlink.MAV_RESULT_DENIED
    vehicle.run(0.1)
    assert any("SYS_FAILURE_EN = 0" in t for t in _statustexts(gcs))
    assert not vehicle.autopilot.failures.outbox


@pytest.mark.parametrize("params, why", [
    ((7, 1, 0), "unsupported failure unit"), ((4, 5, 0), "does not support"), ((102, 2, 3), "instance"),
    ((4, 42, 0), "unknown failure type"), ((4.5, 1, 0), "integers"),
])
def test_bad_injections_are_unsupported_with_a_reason(vehicle, params, why):
    gcs = vehicle.clients["gcs"]
    vehicle.autopilot.params.set("SYS_FAILURE_EN", 1)
    since = len(gcs.received)
    ack = send_command(vehicle, gcs, INJECT, *params)
    assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED
    vehicle.run(0.05)
    assert any(why in t for t in _statustexts(gcs, since))


def test_accepted_injections_are_queued_for_the_vehicle_and_repeats_are_harmless(vehicle):
    gcs = vehicle.clients["gcs"]
    vehicle.autopilot.params.set("SYS_FAILURE_EN", 1)
    for _ in range(2):  # outside flight, and repeated: accepted, the vehicle ignores the repeat
        assert send_command(vehicle, gcs, INJECT, 102, 2, 1).result == mavlink.MAV_RESULT_ACCEPTED
    assert send_command(vehicle, gcs, INJECT, 102, 5, 1).result == mavlink.MAV_RESULT_ACCEPTED  # overlapping
    assert vehicle.autopilot.failures.outbox == [Fault("servo", "stuck", 1)] * 2 + [Fault("servo", "slow", 1)]
    model = FaultModel(reference_airframe())
    model.bind(Plant())
    assert [model.inject(f) for f in vehicle.autopilot.failures.take_outbox()] == [True, False, True]
    assert [f.type for f in model.active] == ["slow"]


def test_injected_link_loss_ignores_the_ground_station_until_cleared(vehicle):
    gcs = vehicle.clients["gcs"]
    ap = vehicle.autopilot
    ap.params.set("SYS_FAILURE_EN", 1)
    assert send_command(vehicle, gcs, INJECT, 105, 1, 0).result == mavlink.MAV_RESULT_ACCEPTED
    before = vehicle.service.counters.get("injected link failure", 0)
    gcs.heartbeat()
    vehicle.run(0.05)
    assert vehicle.service.counters.get("injected link failure", 0) > before
    assert send_command(vehicle, gcs, INJECT, 105, 0, 0).result == mavlink.MAV_RESULT_ACCEPTED  # ok: cleared
    assert not ap.failures.active


def test_battery_wrong_triggers_the_critical_battery_failsafe():
    v = make_vehicle(clients=("gcs",))
    try:
        v.arm_and_take_off()
        ap = v.autopilot
        ap.params.set("SYS_FAILURE_EN", 1)
        assert send_command(v, v.clients["gcs"], INJECT, 100, 4, 0).result == mavlink.MAV_RESULT_ACCEPTED
        v.run(0.5)
        assert "battery-critical" in ap.commander.active_failsafes
        assert ap.commander.mode.name == "LAND"
    finally:
        v.close()


# ---------------------------------------------------------------------- the sim link
def test_failure_message_round_trips_through_the_framing():
    fault = Fault("servo", "off", 2)
    data = Packer(1, 1).pack([failure_message(fault, 1)])
    (msg_id, values), = DatagramParser(1, 1, (ID_COMMAND_LONG,), LinkStats()).parse(data)
    assert msg_id == ID_COMMAND_LONG and values[7] == INJECT and tuple(values[0:3]) == command_params(fault)


def _vehicle_and_software(fault_at=None):
    plant = Plant(seed=2)
    suite = SensorSuite(preset("mocap"), plant.nominal_airframe, seed=2)
    ap = Autopilot(plant.nominal_airframe, params=param_store())
    ap.params.set("SYS_FAILURE_EN", 1)
    software = FlightSoftware(ap)
    from firmware_py.interface.geodesy import Home

    sim = VehicleSim(plant, suite, Home())
    model = install(sim, FaultModel(plant.airframe, [fault_at] if fault_at else []))
    return sim, software, ap, model


def test_forwarded_injection_acts_from_the_next_answer_in_process():
    sim, software, ap, model = _vehicle_and_software()
    peer = InProcessPeer(software, ActuatorScale.from_airframe(sim.plant.nominal_airframe), sim.home)
    sim.run(peer, 0.5, speedup=0.0)
    assert ap.failures.request(Fault("gps", "off"), 0.5)[0] == mavlink.MAV_RESULT_ACCEPTED
    sim.run(peer, 0.012, speedup=0.0)
    assert [f.unit for f in model.active] == ["gps"]
    assert model.events[0][0] == pytest.approx(0.5, abs=1e-9)  # with the answer to the next frame


def test_same_fault_same_time_same_flight():
    def fly():
        sim, software, ap, model = _vehicle_and_software(Fault("motor", "wrong", 1, 0.3))
        peer = InProcessPeer(software, ActuatorScale.from_airframe(sim.plant.nominal_airframe), sim.home)
        ap.commander.arm(force=True)
        ap.commander.takeoff(1.0)
        sim.run(peer, 1.2, speedup=0.0)
        return sim.plant.state_vector, model.events

    assert fly() == fly()


def test_one_rotor_cannot_fly_this_vehicle():
    possible, why = one_rotor_verdict(reference_airframe())
    assert not possible and "yaw torque" in why


# ---------------------------------------------------------------------- detection and response in flight
#: fault -> (phase, detected within s, declared, outcome): "landed" upright within the distance (m) from where
#: the fault struck, "disarmed" (terminated, the reason reported), "down" (disarmed on the ground, any attitude:
#: the lost axis diverged before touch-down), "flying" (undetected, the flight goes on: harmless here).
CASES = [
    ("servo1:stuck", "hover", 0.5, "servo1", ("landed", 3.0)),
    ("servo2:stuck", "hover", 1.0, "servo2", ("landed", 3.0)),
    ("servo2:limp", "hover", 0.5, "servo2", ("down", None)),
    ("motor1:off", "hover", 0.3, "motor1", ("disarmed", None)),
    ("motor2:degraded", "hover", 0.6, "motor2-degraded", ("landed", 1.0)),
    ("gyro:garbage", "hover", 0.2, "gyro", ("disarmed", None)),
    ("accel:off", "hover", 0.2, "accel", ("disarmed", None)),
    ("baro:stuck", "hover", 1.0, "baro", ("flying", None)),
    ("mag:garbage", "hover", 0.5, "mag", ("flying", None)),
    ("servo1:stuck", "figure8", 0.5, "servo1", ("landed", 4.5)),
    ("servo2:stuck", "figure8", 1.0, "servo2", ("landed", 4.5)),
    ("servo1:limp", "figure8", 0.5, "servo1", ("landed", 5.0)),
    ("servo1:slow", "figure8", None, None, ("flying", None)),
    ("motor1:off", "figure8", 0.3, "motor1", ("disarmed", None)),
    ("gps:off", "figure8", 0.6, "gps", ("flying", None)),
]


@pytest.mark.slow
@pytest.mark.parametrize("fault, phase, within_s, name, outcome", CASES, ids=[f"{c[0]}-{c[1]}" for c in CASES])
def test_fault_is_detected_and_handled(fault, phase, within_s, name, outcome):
    r = fault_flight(fault, phase, sensors="mocap_gps" if fault.startswith("gps") else "mocap")
    if name is None:
        assert not r["declared"]
    else:
        assert r["declared"] and r["declared"][0] == name, r["declared"]
        assert r["detected_s"] <= within_s
        assert any(t.startswith("failsafe: ") for t in r["texts"]), r["texts"]
    kind, distance = outcome
    if kind == "landed":
        assert not r["armed"] and r["on_ground"] and r["upright"], r
        assert r["distance_m"] <= distance
    elif kind == "disarmed":
        assert not r["armed"] and any("disarmed" in t or "terminated" in t for t in r["texts"]), r["texts"]
    elif kind == "down":
        assert not r["armed"] and r["on_ground"]
    else:
        assert r["armed"] and not r["on_ground"] and r["upright"]


@pytest.mark.slow
@pytest.mark.parametrize("fault, action", [("gps:off", "motion capture"), ("vio:off", "GNSS")])
def test_position_source_switch(fault, action):
    r = fault_flight(fault, "hover", sensors="mocap_gps", after_s=6.0)
    assert r["declared"] == [fault.split(":")[0]]
    assert any(action in t for t in r["texts"]), r["texts"]
    assert r["armed"] and r["mode"].name == "HOLD" and r["distance_m"] < 0.5


@pytest.mark.slow
def test_gps_loss_without_another_source_lands():
    r = fault_flight("gps:off", "hover", sensors="gps", after_s=15.0)
    assert r["declared"] == ["gps"] and any("landing" in t for t in r["texts"])
    assert not r["armed"] and r["on_ground"] and r["upright"]
