"""Helpers of the ground-station tests (no tests here): an in-process vehicle with its
GcsService, a raw pymavlink client, and a background runner at a bounded speed-up.

Everything binds 127.0.0.1 with ephemeral ports, so test files run side by side; every
wait is bounded, by vehicle time where the vehicle is stepped synchronously.
"""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import dataclass, field


from firmware_py.autopilot import Autopilot
from firmware_py.mavlink import GcsService, LinkConfig
from firmware_py.mavlink.dialect import mavlink
from firmware_py.params import ParamStore, all_param_defs
from sitl.inprocess import InProcessSim
from sitl.plant import Plant
from sitl.sensors import SensorSuite, preset

LOOPBACK = "127.0.0.1"
GCS_SYSID, GCS_COMPID = 245, 190


def free_udp_port() -> int:
    """A UDP port that was free a moment ago (for clients that bind by themselves)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((LOOPBACK, 0))
        return s.getsockname()[1]


def param_store(path=None) -> ParamStore:
    """Every autopilot parameter plus the ground-station ones (battery)."""
    return ParamStore(all_param_defs(), path=path)


class Client:
    """A raw MAVLink 2 client on an ephemeral loopback port (pymavlink, no mavutil)."""

    def __init__(self, sysid: int = GCS_SYSID, compid: int = GCS_COMPID) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((LOOPBACK, 0))
        self.sock.setblocking(False)
        self.address = self.sock.getsockname()
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.target: tuple[str, int] | None = None
        self.received: list = []

    def close(self) -> None:
        self.sock.close()

    def sign(self, key: bytes | None, link_id: int = 1, timestamp: int | None = None) -> None:
        """Sign outgoing frames with ``key`` (None: stop signing)."""
        s = self.mav.signing
        s.secret_key = key
        s.sign_outgoing = key is not None
        s.link_id = link_id
        if timestamp is not None:
            s.timestamp = timestamp
        elif key is not None:
            s.timestamp = max(s.timestamp, int((time.time() - 1420070400) * 1e5))

    def send(self, msg) -> bytes:
        """Send ``msg`` to the vehicle link; return the frame."""
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        self.sock.sendto(buf, self.target)
        return buf

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.target)

    def drain(self) -> list:
        """Read and parse everything waiting; keep and return the new messages."""
        new = []
        while True:
            try:
                data, _ = self.sock.recvfrom(65536)
            except (BlockingIOError, ConnectionRefusedError):
                break
            for m in self.parser.parse_buffer(data) or []:
                if m.get_msgId() >= 0:
                    new.append(m)
        self.received.extend(new)
        return new

    def of_type(self, name: str, since: int = 0) -> list:
        return [m for m in self.received[since:] if m.get_type() == name]

    def heartbeat(self):
        return self.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                                           0, 0, mavlink.MAV_STATE_ACTIVE, 3))

    def command_long(self, command: int, *params: float, confirmation: int = 0, target=(1, 1)):
        p = list(params) + [0.0] * (7 - len(params))
        return self.send(mavlink.MAVLink_command_long_message(target[0], target[1], command, confirmation, *p))

    def command_int(self, command: int, frame: int = 0, params=(0.0, 0.0, 0.0, 0.0), x: int = 0, y: int = 0,
                    z: float = 0.0, target=(1, 1)):
        return self.send(mavlink.MAVLink_command_int_message(target[0], target[1], frame, command, 0, 0,
                                                             *params, x, y, z))


@dataclass
class Vehicle:
    """Plant, sensors, autopilot and GcsService in one process, stepped by the test."""

    sim: InProcessSim
    autopilot: Autopilot
    service: GcsService
    clients: dict = field(default_factory=dict)
    wall: object = None

    @property
    def time_s(self) -> float:
        return self.sim.plant.time_s

    def now(self) -> float:
        return self.wall() if self.wall is not None else time.monotonic()

    def step(self, frames: int = 1) -> None:
        for _ in range(frames):
            sample = self.sim.step()
            self.service.poll(self.now(), sample.frame)

    def run(self, seconds: float) -> None:
        """Step ``seconds`` of vehicle time, draining the clients as it goes."""
        end = self.time_s + seconds - 1e-9
        while self.time_s < end:
            self.step()
            for c in self.clients.values():
                c.drain()

    def run_until(self, predicate, timeout_s: float, what: str = "condition") -> float:
        """Step until ``predicate()`` holds; fail after ``timeout_s`` of vehicle time."""
        end = self.time_s + timeout_s
        while self.time_s < end:
            self.step()
            for c in self.clients.values():
                c.drain()
            if predicate():
                return self.time_s
        raise AssertionError(f"{what} not met within {timeout_s} s of vehicle time (t = {self.time_s:.2f} s)")

    def wait_message(self, client: Client, name: str, predicate=lambda m: True, timeout_s: float = 2.0,
                     since: int | None = None):
        """Step until ``client`` has a message ``name`` matching ``predicate`` after index ``since``."""
        start = len(client.received) if since is None else since
        found = []

        def seen():
            found[:] = [m for m in client.of_type(name, start) if predicate(m)]
            return bool(found)

        self.run_until(seen, timeout_s, f"{name} on the client")
        return found[0]

    def arm_and_take_off(self, altitude_m: float = 1.5, timeout_s: float = 40.0) -> None:
        """Converge, arm, take off, wait for hold (through the commander)."""
        ap = self.autopilot
        self.run_until(lambda: ap.estimate is not None and ap.estimate.converged, timeout_s, "estimator converged")
        assert ap.commander.arm()
        assert ap.commander.takeoff(altitude_m)
        from firmware_py.commander import Mode
        self.run_until(lambda: ap.commander.mode is Mode.HOLD, timeout_s, "take-off complete")

    def close(self) -> None:
        self.service.close()
        for c in self.clients.values():
            c.close()


def make_vehicle(clients=("gcs", "api"), sensors: str = "mocap_gps", seed: int = 1, signing=None, params=None,
                 wall=None, remote=True, **service_kw) -> Vehicle:
    """A vehicle whose links send first to fresh clients (one per link name)."""
    plant = Plant(seed=seed)
    suite = SensorSuite(preset(sensors), plant.nominal_airframe, seed=seed)
    autopilot = Autopilot(plant.nominal_airframe, params=params if params is not None else param_store())
    made = {}
    links = []
    try:
        for name in clients:
            c = Client()
            made[name] = c
            links.append(LinkConfig(name, (LOOPBACK, 0), c.address if remote else None,
                                    signing=signing if name == "gcs" else None))
        service = GcsService(autopilot, links, **service_kw)
    except Exception:
        for c in made.values():
            c.close()
        raise
    for name, c in made.items():
        c.target = service.link(name).local_address
    return Vehicle(InProcessSim(plant, suite, autopilot), autopilot, service, made, wall)


class Runner:
    """Steps a vehicle in a background thread at most ``speed`` times real time.

    The thread polls the service after every frame; :meth:`stop` ends it (also when the
    test fails) and re-raises anything the thread raised.
    """

    def __init__(self, vehicle: Vehicle, speed: float = 2.0, max_vehicle_s: float = 600.0) -> None:
        self.vehicle = vehicle
        self.speed = speed
        self.max_vehicle_s = max_vehicle_s
        self._stop = threading.Event()
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, name="sitl-runner", daemon=True)

    def __enter__(self) -> "Runner":
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def _run(self) -> None:
        v = self.vehicle
        t0_wall = time.monotonic()
        t0_sim = v.time_s
        try:
            while not self._stop.is_set() and v.time_s - t0_sim < self.max_vehicle_s:
                v.step()
                ahead = (v.time_s - t0_sim) / self.speed - (time.monotonic() - t0_wall)
                if ahead > 0.002:
                    time.sleep(ahead)
        except BaseException as exc:  # reported by stop()
            self.error = exc

    def stop(self) -> None:
        self._stop.set()
        self.thread.join(timeout=10.0)
        if self.thread.is_alive():
            raise RuntimeError("the SITL runner thread did not stop")
        if self.error is not None:
            raise self.error

    def wait(self, predicate, timeout_wall_s: float, what: str = "condition") -> None:
        """Wait (wall clock, bounded) for ``predicate()`` while the thread flies."""
        end = time.monotonic() + timeout_wall_s
        while time.monotonic() < end:
            if self.error is not None:
                raise self.error
            if predicate():
                return
            time.sleep(0.01)
        raise AssertionError(f"{what} not met within {timeout_wall_s} s (vehicle t = {self.vehicle.time_s:.2f} s)")


# ---------------------------------------------------------------------------------- commands
def ack_of(vehicle, client, command, since=None, timeout_s=1.0):
    return vehicle.wait_message(client, "COMMAND_ACK", lambda m: m.command == command, timeout_s, since)


def send_command(vehicle, client, command, *params, **kw):
    since = len(client.received)
    client.command_long(command, *params, **kw)
    return ack_of(vehicle, client, command, since)
