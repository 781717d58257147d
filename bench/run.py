"""Performance table: ``python bench/run.py`` (results are kept in docs/performance.md).

Each row is the median of several repeats on this machine; the machines are shared and
noisy, so read the figures as ratios and orders of magnitude.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from firmware_py.interface.airframe import reference_airframe
from firmware_py.interface.messages import ActuatorCommand
from sitl.plant import BatchPlant, Plant


def _median_time(fn, repeats: int) -> float:
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return statistics.median(samples)


def _best_cpu_time(fn, repeats: int) -> float:
    """The least CPU time of this thread over ``repeats`` calls (a shared machine's preemptions excluded)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.thread_time()
        fn()
        best = min(best, time.thread_time() - t0)
    return best


def _interpreted():
    """Context: the plant's interpreted path (as with MMC_NATIVE=0), for comparison."""
    import contextlib

    from sitl import kernel

    @contextlib.contextmanager
    def swap():
        saved = kernel.run, kernel.truth, kernel.NATIVE
        kernel.run, kernel.truth, kernel.NATIVE = kernel.run_python, kernel.truth_python, None
        try:
            yield
        finally:
            kernel.run, kernel.truth, kernel.NATIVE = saved

    return swap()


def bench_plant_step(repeats: int, with_sensors: bool = False, label: str = "") -> tuple[str, float, str]:
    from sitl.sensors import SensorSuite, preset

    plant = Plant(on_ground=False, position_ned_m=(0.0, 0.0, -10.0))
    sensors = SensorSuite(preset("mocap"), plant.nominal_airframe, seed=1)
    om = plant.airframe.hover_rotor_speed_rad_s
    commands = [ActuatorCommand((om + 2.0 * np.sin(k / 7), om), (0.001 * np.cos(k / 5), 0.0)) for k in range(250)]
    commands = [ActuatorCommand(tuple(map(float, c.rotor_speed_rad_s)), tuple(map(float, c.mass_position_m)))
                for c in commands]

    def run():
        for c in commands:
            truth = plant.step(c, 0.004)
            if with_sensors:
                sensors.sample(truth)

    t = _median_time(run, repeats)
    what = "plant + mocap sensors" if with_sensors else "plant"
    return f"{what} per RK4 step, one vehicle, 1 kHz, truth at 250 Hz{label}", t / 1000 * 1e6, "us/step"


def bench_batch(repeats: int, n: int = 1000, label: str = "") -> tuple[str, float, str]:
    af = reference_airframe()
    batch = BatchPlant([af] * n)
    om = np.full((n, 2), af.hover_rotor_speed_rad_s)
    ms = np.zeros((n, 2))
    t = _median_time(lambda: batch.step(om, ms, 0.01), repeats)
    return f"batch of {n} vehicles, RK4 at 1 kHz{label}", n * 10 / t, "vehicle-steps/s"


def bench_closed_loop(frames: int = 2500) -> list[tuple[str, float, str]]:
    """Sensors, autopilot step and the whole in-process loop, flying the paper's figure-8."""
    from firmware_py.autopilot import Autopilot
    from firmware_py.commander import MissionLeg
    from firmware_py.navigation.feasibility import check_feasibility
    from firmware_py.navigation.trajectory import paper_figure8
    from sitl.inprocess import InProcessSim
    from sitl.sensors import SensorSuite, preset

    plant = Plant()
    sensors = SensorSuite(preset("mocap"), plant.nominal_airframe, seed=1)
    autopilot = Autopilot(plant.nominal_airframe)
    sim = InProcessSim(plant, sensors, autopilot)
    while not (autopilot.estimate is not None and autopilot.estimate.converged):
        sim.step()
    autopilot.commander.arm()
    autopilot.commander.takeoff(1.4)
    sim.run(10.0)
    figure8 = paper_figure8(centre_altitude_m=1.5)
    check_feasibility(figure8, autopilot.airframe)
    autopilot.commander.set_mission([MissionLeg(0, "figure-8", lambda start: figure8)])
    autopilot.commander.start_mission()
    t_sensors = t_autopilot = t_plant = 0.0
    for _ in range(frames):
        t0 = time.perf_counter()
        frame = sensors.sample(plant.truth)
        t1 = time.perf_counter()
        command = autopilot.step(frame)
        t2 = time.perf_counter()
        plant.step(command, 0.004)
        t3 = time.perf_counter()
        t_sensors += t1 - t0
        t_autopilot += t2 - t1
        t_plant += t3 - t2
    total = t_sensors + t_autopilot + t_plant
    return [
        ("sensor suite, one 250 Hz frame (mocap preset)", t_sensors / frames * 1e6, "us/frame"),
        ("autopilot step: estimator + commander + LQR + allocation", t_autopilot / frames * 1e6, "us/frame"),
        ("plant, one 250 Hz frame (4 RK4 steps + truth)", t_plant / frames * 1e6, "us/frame"),
        ("in-process closed loop, figure-8 in flight", frames * 0.004 / total, "x real time"),
    ]


def bench_components(repeats: int) -> list[tuple[str, float, str]]:
    """The per-call costs the unit tests used to bound: LQR design, controller, estimator, sensor suite."""
    import math

    from firmware_py.control.controller import Controller
    from firmware_py.control.design import design
    from firmware_py.control.params import PARAMS
    from firmware_py.estimation.estimator import Estimator
    from firmware_py.estimation.state import EstimatorState
    from firmware_py.interface.geodesy import Home
    from firmware_py.navigation.trajectory import paper_figure8
    from firmware_py.params import ParamStore
    from sitl.sensors import SensorSuite, preset

    airframe = reference_airframe()
    store = ParamStore(PARAMS)
    design_s = _median_time(lambda: design(airframe, store), repeats)
    ctrl = Controller(airframe)
    point = paper_figure8(0.4).sample(60.0)
    est = EstimatorState(0, (0.01, 0.9, -1.6), (0.0, 0.1, 0.0), (0.9999, 0.01, 0.002, 0.003), (0.02, 0.004, 0.006),
                         (0.01, 0.02, 0.0), (0.001, 0.002), (198.0, 199.0))

    def controller_calls():
        for _ in range(500):
            ctrl.update(est, point, 0.004)

    controller_s = _median_time(controller_calls, repeats) / 500
    plant = Plant(on_ground=False, position_ned_m=(0.0, 0.0, -2.0))
    hover = plant.airframe.hover_rotor_speed_rad_s
    suite = SensorSuite(preset("rtk"), plant.nominal_airframe, Home(), seed=1)
    frames = []
    for k in range(7500):
        frames.append(suite.sample(plant.truth))
        plant.step(ActuatorCommand((hover, hover), (0.002 * math.sin(0.01 * k), 0.0)), 0.004)
    best = math.inf
    for _ in range(max(1, repeats // 2)):
        estimator = Estimator(None, Home())
        for f in frames[:2500]:
            estimator.update(f)
        t0 = time.perf_counter()
        for f in frames[2500:]:
            estimator.update(f)
        best = min(best, (time.perf_counter() - t0) / 5000)
    truths = [plant.truth] * 2000
    sensors = SensorSuite(preset("mocap_gps"), plant.nominal_airframe, Home(), seed=1)

    def sample_all():
        for t in truths:
            sensors.sample(t)

    sample_s = _median_time(sample_all, repeats) / len(truths)
    return [
        ("LQR design (both lateral channels, yaw and height)", design_s * 1e3, "ms"),
        ("Controller.update, figure-8 point", controller_s * 1e6, "us/call"),
        ("Estimator.update, rtk preset, hover", best * 1e6, "us/frame"),
        ("SensorSuite.sample, mocap_gps preset", sample_s * 1e6, "us/frame"),
    ]


def bench_gcs_signing(repeats: int, frames: int = 2000) -> list[tuple[str, float, str]]:
    """Cost per telemetry frame of a GCS link: no signing, signing-capable without a key, signed.

    Frames as a poll sends them (wire values, bundled, flushed every 20 frames) to a loopback
    socket that is drained between repeats; and :meth:`Signing.sign_frames` alone. CPU time.
    """
    import socket

    from firmware_py.interface.framing import Packer
    from firmware_py.interface.ids import ID_HIL_STATE_QUATERNION
    from firmware_py.mavlink import LinkConfig, Signing, UdpLink, key_from_passphrase

    values = (1_234_567, 1.0, 0.0, 0.0, 0.0, 0.1, -0.2, 0.3, 473_977_418, 85_455_939, 488_000, 10, -20, 30,
              100, 120, 5, -3, 981)
    key = key_from_passphrase("bench")
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)

    def drain():
        try:
            while True:
                rx.recv(65536)
        except BlockingIOError:
            pass

    rows = []
    for label, signing in (("no signing (--no-gcs-signing)", None),
                           ("signing-capable, no key yet (the default)", Signing()),
                           ("signed", Signing(key=key))):
        link = UdpLink(LinkConfig("gcs", ("127.0.0.1", 0), rx.getsockname(), signing=signing), 1)

        def run():
            for i in range(frames // 20):
                link.begin_bundle()
                for _ in range(20):
                    link.send_wire(ID_HIL_STATE_QUATERNION, values)
                link.flush_bundle()
            drain()

        rows.append((f"GCS link frame, {label}", _best_cpu_time(run, repeats) / frames * 1e6, "us/frame"))
        link.close()
    rx.close()
    signer = Signing(key=key)
    plain = Packer(1, 1, cache_headers=False).pack(((ID_HIL_STATE_QUATERNION, values),))  # as a link holds it
    batch = [plain] * 20  # a poll's worth, signed in one call as a link does
    sign_s = _best_cpu_time(lambda: [signer.sign_frames(batch) for _ in range(frames // 20)], repeats) / frames
    rows.append(("Signing.sign_frames alone (HIL_STATE_QUATERNION, 20 per call)", sign_s * 1e6, "us/frame"))
    return rows


def bench_gcs_poll(repeats: int, frames: int = 2500) -> list[tuple[str, float, str]]:
    """``GcsService.poll`` per frame in flight (streams and the forwarded truth), by GCS-link signing.

    One in-process vehicle in flight; the three services take turns (in rotating order) on the
    same frames, each sending to a loopback socket drained every frame; the thread's CPU time,
    best of ``repeats`` means.
    """
    import socket

    from firmware_py.autopilot import Autopilot
    from firmware_py.interface.hil_codec import truth_message
    from firmware_py.interface.ids import ID_HIL_STATE_QUATERNION
    from firmware_py.mavlink import GcsService, LinkConfig, Signing, key_from_passphrase
    from firmware_py.params import ParamStore, all_param_defs
    from sitl.inprocess import InProcessSim
    from sitl.sensors import SensorSuite, preset

    plant = Plant(seed=1)
    autopilot = Autopilot(plant.nominal_airframe, params=ParamStore(all_param_defs()))
    sim = InProcessSim(plant, SensorSuite(preset("mocap_gps"), plant.nominal_airframe, seed=1), autopilot)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    labels = ("no signing", "signing-capable, no key yet (the default)", "signed")
    services = [GcsService(autopilot, [LinkConfig("gcs", ("127.0.0.1", 0), rx.getsockname(), signing=sig)])
                for sig in (None, Signing(), Signing(key=key_from_passphrase("bench")))]
    for _ in range(2500):  # converge, arm, climb: a vehicle in flight
        sim.step()
    autopilot.commander.arm()
    autopilot.commander.takeoff(1.5)
    totals = [[] for _ in services]
    for _ in range(repeats):
        spent = [0.0] * len(services)
        for _ in range(frames):
            sample = sim.step()
            truth = truth_message(plant.truth, autopilot.home)[1]
            for k in range(len(services)):
                i = (k + sample.frame.time_us // 4000) % len(services)  # each takes its turn first
                service = services[i]
                service.queue_wire(ID_HIL_STATE_QUATERNION, truth)
                t0 = time.thread_time()  # CPU time: a shared machine's preemptions do not count
                service.poll(time.monotonic(), sample.frame)
                spent[i] += time.thread_time() - t0
            try:
                while True:
                    rx.recv(65536)
            except BlockingIOError:
                pass
        for i, s in enumerate(spent):
            totals[i].append(s / frames)
    for service in services:
        service.close()
    rx.close()
    return [(f"GcsService.poll per frame in flight, GCS link {label}", min(t) * 1e6, "us/frame")
            for label, t in zip(labels, totals)]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--no-lockstep", action="store_true", help="skip the two-process lockstep table")
    args = parser.parse_args(argv)
    from sitl import kernel

    rows = [bench_plant_step(args.repeats), bench_plant_step(args.repeats, with_sensors=True),
            bench_batch(args.repeats)]
    if kernel.NATIVE is not None:
        with _interpreted():
            rows += [bench_plant_step(args.repeats, label=" (interpreted)"),
                     bench_batch(args.repeats, label=" (interpreted, numpy)")]
    rows += bench_components(args.repeats)
    rows += bench_gcs_signing(args.repeats)
    rows += bench_gcs_poll(args.repeats)
    rows += bench_closed_loop()
    print(f"| {'benchmark':76s} | {'value':>12s} | unit |")
    print(f"|{'-' * 78}|{'-' * 14}|------|")
    for name, value, unit in rows:
        print(f"| {name:76s} | {value:12.4g} | {unit} |")
    if not args.no_lockstep:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        import lockstep

        print()
        lockstep.main(["--sim", "20", "--long", "0"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
