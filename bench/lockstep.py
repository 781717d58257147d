"""Lockstep benchmark: ``python bench/lockstep.py`` (results are kept in docs/performance.md).

Measured in one run, so that the figures can be compared with each other:

* the *bare floor*: a HIL_SENSOR / HIL_ACTUATOR_CONTROLS round trip between two Python
  processes over loopback with the link's own sockets and codec, no simulation (the cost
  of the transport alone), with the scheduler's placement and with both on one CPU;
* the two-process SITL: ``mmc-vehicle`` and ``mmc-autopilot`` at ``--speedup 0``, 1 kHz
  physics, 250 Hz frames, sensors, truth messages at 50 Hz, a scripted take-off and hover;
  real-time factor from the vehicle's own account (lockstep time only), median of
  ``--repeat`` runs, with the scheduler's placement and with both on one CPU (``--cpu``);
* the same vehicle and flight software in one process (:class:`sitl.vehicle_main.InProcessPeer`);
* the vehicle alone (plant + sensors per frame, no autopilot) and the autopilot step
  alone, which bound what the lockstep can reach;
* RSS of both processes over a long simulated flight (``--long``), sampled from /proc.

The machines are shared and noisy: read ratios and orders of magnitude.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from firmware_py.interface.framing import DatagramParser, LinkStats, Packer
from firmware_py.interface.hil_codec import ActuatorScale, command_message, frame_messages
from firmware_py.interface.ids import AUTOPILOT_COMPONENT, ID_HIL_ACTUATOR_CONTROLS, ID_HIL_SENSOR, VEHICLE_COMPONENT
from firmware_py.interface.messages import ActuatorCommand, SensorFrame
from firmware_py.interface.process import parse_cpus, parse_spin, pin_cpus
from firmware_py.interface.transport import DEFAULT_SIM_LINK, SIM_LINKS, DatagramEndpoint, sim_address
from host import describe_host

PY = sys.executable
FRAME_S = 0.004
SPLIT_SPIN_S = 0.002  # the busy-poll of the split placement: longer than a frame's round trip


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _echo(port: int, spin_s: float, sim_link: str) -> None:
    """Child of the floor measurement: answer each HIL_SENSOR with HIL_ACTUATOR_CONTROLS."""
    stats = LinkStats()
    endpoint = DatagramEndpoint(port, stats, spin_s, kind=sim_link)
    parser = DatagramParser(1, VEHICLE_COMPONENT, (ID_HIL_SENSOR,), stats)
    packer = Packer(1, AUTOPILOT_COMPONENT)
    scale = ActuatorScale(1.0, 1.0)
    command = ActuatorCommand((0.5, 0.5), (0.0, 0.0), armed=True)
    while True:
        got = endpoint.receive(3.0)
        if got is None:
            return
        for _, values in parser.parse(got[0]):
            endpoint.send(packer.pack([command_message(command, values[0], scale)]), got[1])


def bench_floor(frames: int, spin_s: float, cpu: str | None = None, sim_link: str = "udp") -> float:
    """Median-of-3 round trip in microseconds of the bare HIL_SENSOR / HIL_ACTUATOR_CONTROLS exchange.

    ``cpu``: pin both ends to this CPU list (this process only while it measures). ``sim_link``:
    the sockets (``udp`` or ``unix``).
    """
    port = _free_port()
    child = subprocess.Popen([PY, __file__, "--echo", str(port), "--spin", repr(spin_s), "--sim-link", sim_link]
                             + (["--echo-cpu", cpu] if cpu is not None else []), start_new_session=True)
    placement = os.sched_getaffinity(0)
    try:
        time.sleep(0.5)
        if cpu is not None:
            pin_cpus(parse_cpus(cpu))
        stats = LinkStats()
        endpoint = DatagramEndpoint(0, stats, spin_s, kind=sim_link)
        echo = sim_address(sim_link, port)
        parser = DatagramParser(1, AUTOPILOT_COMPONENT, (ID_HIL_ACTUATOR_CONTROLS,), stats)
        packer = Packer(1, VEHICLE_COMPONENT)
        runs = []
        t_us = 0
        for _ in range(3):
            t0 = time.perf_counter()
            for _ in range(frames):
                t_us += 4000
                frame = SensorFrame(t_us, (0.1, 0.1, -9.8), (0.0, 0.0, 0.0), (0.2, 0.0, 0.4), 101300.0, 100.0, 20.0,
                                    (0.0, 0.0), (0.0, 0.0), True, True, None, None)
                endpoint.send(packer.pack(frame_messages(frame)[-1:]), echo)
                while True:
                    got = endpoint.receive(1.0)
                    if got is None:
                        raise RuntimeError("echo process did not answer")
                    if any(values[0] == t_us for _, values in parser.parse(got[0])):
                        break
            runs.append((time.perf_counter() - t0) / frames * 1e6)
        endpoint.close()
        return statistics.median(runs)
    finally:
        os.sched_setaffinity(0, placement)
        os.killpg(child.pid, signal.SIGKILL)
        child.wait(5)


def _rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def bench_two_process(sim_s: float, autopilot: str, spin: str = "auto", rss_every_s: float | None = None,
                      cpu: str | tuple[str, str] | None = None, log_dir: str | None = None,
                      params: dict[str, float] | None = None, sim_link: str = "udp") -> dict:
    """Run a two-process flight of ``sim_s`` vehicle seconds; RTF and (optionally) RSS samples.

    ``spin``: the ``--spin`` of both programs. ``cpu``: the ``--cpu`` of both programs, or
    ``(vehicle's, autopilot's)`` (as ``mmc-sitl --split-cpus``); None: the scheduler places them.
    ``log_dir``: the autopilot's ``--log-dir`` (ULog flight logging on). ``params``: parameters
    the autopilot starts with (through a ``--param-file``), e.g. ``{"SIM_BAT_DRAIN": 0}`` for a
    flight the battery failsafe does not end. ``sim_link``: the autopilot's ``--sim-link``.
    """
    sensors = "mocap" if autopilot == "standin" else "gps"
    port = _free_port()
    cpus = (cpu, cpu) if cpu is None or isinstance(cpu, str) else cpu
    with tempfile.TemporaryDirectory() as tmp:
        vstats = Path(tmp) / "v.json"
        param_args = []
        if params:
            (Path(tmp) / "params.json").write_text(json.dumps(params))
            param_args = ["--param-file", str(Path(tmp) / "params.json")]
        common = ["--spin", spin, "--peer-timeout", "5"]
        vehicle = subprocess.Popen(
            [PY, "-m", "sitl.vehicle_main", "--sensors", sensors, "--speedup", "0", "--duration", repr(sim_s),
             "--port", str(port), "--stats-json", str(vstats), *common]
            + (["--cpu", cpus[0]] if cpus[0] is not None else []),
            cwd=ROOT, start_new_session=True, stderr=subprocess.DEVNULL)
        pilot = subprocess.Popen(
            [PY, "-m", "firmware_py.autopilot_main", "--autopilot", autopilot, "--script", "takeoff-hover-land",
             "--script-hover", repr(sim_s), "--script-give-up", repr(sim_s + 60), "--vehicle-port", str(port),
             "--sim-link", sim_link, *common] + (["--cpu", cpus[1]] if cpus[1] is not None else [])
            + (["--log-dir", log_dir] if log_dir is not None and autopilot == "real" else []) + param_args,
            cwd=ROOT, start_new_session=True, stderr=subprocess.DEVNULL)
        samples = []
        try:
            next_sample = time.monotonic()
            while vehicle.poll() is None:
                if rss_every_s is not None and time.monotonic() >= next_sample:
                    samples.append((time.monotonic(), _rss_kb(vehicle.pid), _rss_kb(pilot.pid)))
                    next_sample += rss_every_s
                time.sleep(0.05)
            pilot.wait(10)
        finally:
            for p in (vehicle, pilot):
                if p.poll() is None:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait(5)
        result = json.loads(vstats.read_text())
    result["rtf"] = result["sim_time_s"] / result["wall_s"]
    result["rss"] = samples
    return result


def bench_inprocess(sim_s: float, autopilot: str, gcs: bool = True) -> float:
    """Real-time factor of the same flight with vehicle and flight software in this process.

    ``gcs`` False: without the ground-station links (no sockets at all: the in-process mode
    of batch work and tests)."""
    from firmware_py.autopilot_main import add_software_options, build_software
    from firmware_py.interface.airframe import reference_airframe
    from sitl.vehicle_main import InProcessPeer, build_parser, build_vehicle

    sensors = "mocap" if autopilot == "standin" else "gps"
    sim, scale = build_vehicle(build_parser().parse_args(["--sensors", sensors]))
    p = argparse.ArgumentParser()
    add_software_options(p)
    args = p.parse_args(["--autopilot", autopilot, "--script", "takeoff-hover-land", "--script-hover", repr(sim_s),
                         "--script-give-up", repr(sim_s + 60)] + ([] if gcs else ["--no-gcs"]))
    software = build_software(args, reference_airframe(), sim.home)
    return sim.run(InProcessPeer(software, scale, sim.home), sim_s, 0.0).real_time_factor


def bench_parts(frames: int, autopilot: str) -> tuple[float, float]:
    """Per-frame cost in microseconds of the vehicle alone (plant + sensors) and of the autopilot step."""
    from firmware_py.standin import StandInAutopilot
    from firmware_py.interface.hil_codec import quantise_frame
    from firmware_py.interface.messages import ActuatorCommand
    from sitl.plant import Plant
    from sitl.sensors import SensorSuite

    plant = Plant(on_ground=False, position_ned_m=(0.0, 0.0, -2.0))
    sensors = SensorSuite("mocap" if autopilot == "standin" else "gps")
    hover = plant.airframe.hover_rotor_speed_rad_s
    command = ActuatorCommand((hover, hover), (0.0, 0.0))
    recorded = []
    t0 = time.perf_counter()
    for _ in range(frames):
        recorded.append(sensors.sample(plant.truth))
        plant.step(command, FRAME_S)
    vehicle_us = (time.perf_counter() - t0) / frames * 1e6
    if autopilot == "standin":
        pilot = StandInAutopilot()
    else:
        from firmware_py.autopilot import Autopilot

        pilot = Autopilot()
    frames_q = [quantise_frame(f) for f in recorded]
    t0 = time.perf_counter()
    for f in frames_q:
        pilot.step(f)
    return vehicle_us, (time.perf_counter() - t0) / frames * 1e6


def _real_available() -> bool:
    try:
        from firmware_py.autopilot import Autopilot

        Autopilot()
        return True
    except Exception:  # the stack is under construction elsewhere: measure what runs
        return False


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sim", type=float, default=30.0, help="simulated seconds of each RTF run")
    parser.add_argument("--long", type=float, default=600.0, help="simulated seconds of the RSS run (0: skip)")
    parser.add_argument("--spin", default="auto", help="--spin of both programs (their default: auto)")
    parser.add_argument("--cpu", default="0", help="CPU of the one-CPU runs (both programs pinned to it)")
    parser.add_argument("--repeat", type=int, default=3, help="two-process runs per placement (the median is shown)")
    parser.add_argument("--log-dir", help="the autopilot's --log-dir in the RSS run (ULog flight logging on)")
    parser.add_argument("--sim-link", choices=SIM_LINKS, default=DEFAULT_SIM_LINK,
                        help="the sim link's sockets (default: mmc-sitl's, unix on Linux)")
    parser.add_argument("--echo", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--echo-cpu", type=parse_cpus, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.echo is not None:
        pin_cpus(args.echo_cpu)
        _echo(args.echo, float(args.spin), args.sim_link)
        return 0
    spin_s = parse_spin(args.spin)[0]
    kinds = ["standin"] + (["real"] if _real_available() else [])
    print(f"lockstep benchmark: 1 kHz physics, 250 Hz frames, speedup 0, --spin {args.spin}, {args.sim_link} sim link; "
          f"{describe_host()}")
    placements = ((None, "any CPU"), (args.cpu, f"CPU {args.cpu}"))
    allowed = sorted(os.sched_getaffinity(0))
    split = (str(allowed[0]), str(allowed[1])) if len(allowed) >= 2 else None
    for spin in sorted({0.0, spin_s, SPLIT_SPIN_S}):
        for cpu, where in placements:
            floor = bench_floor(2000, spin, cpu, args.sim_link)
            print(f"bare floor (spin {spin * 1e6:.0f} us, {where}): {floor:.0f} us per HIL_SENSOR/HIL_ACTUATOR_CONTROLS"
                  f" round trip -> at most {FRAME_S * 1e6 / floor:.0f}x real time for the transport alone")
    for kind in kinds:
        vehicle_us, pilot_us = bench_parts(1000, kind)
        print(f"[{kind}] vehicle alone {vehicle_us:.0f} us/frame, autopilot step {pilot_us:.0f} us/frame "
              f"-> serial compute bound {FRAME_S * 1e6 / (vehicle_us + pilot_us):.1f}x")
        # both on one CPU without the busy-poll, as mmc-sitl --cpu N runs them (it would hold the other one up)
        runs_of = [(None, args.spin, "any CPU"), (args.cpu, "0" if args.spin == "auto" else args.spin,
                                                   f"CPU {args.cpu}")]
        if split is not None:
            runs_of.append((split, repr(SPLIT_SPIN_S), f"vehicle on CPU {split[0]}, autopilot on CPU {split[1]}, "
                                                       f"spin {SPLIT_SPIN_S * 1e3:g} ms (mmc-sitl --split-cpus)"))
        for cpu, spin, where in runs_of:
            runs = sorted((bench_two_process(args.sim, kind, spin, cpu=cpu, sim_link=args.sim_link)
                           for _ in range(args.repeat)),
                          key=lambda r: r["rtf"])
            two = runs[len(runs) // 2]
            spread = ", ".join(f"{r['rtf']:.1f}" for r in runs)
            print(f"[{kind}] two-process, {where}: {two['rtf']:.1f}x real time (median of {len(runs)}: {spread}; "
                  f"{two['wall_s'] / two['frames'] * 1e6:.0f} us/frame; resent {two['link']['resent']})")
        if kind == "real":
            print(f"[{kind}] in-process, no sockets (--no-gcs): {bench_inprocess(args.sim, kind, gcs=False):.1f}x "
                  f"real time; with the ground-station links: {bench_inprocess(args.sim, kind):.1f}x")
        else:
            print(f"[{kind}] in-process:  {bench_inprocess(args.sim, kind):.1f}x real time")
    if args.long > 0:
        for kind in kinds:
            run = bench_two_process(args.long, kind, args.spin, rss_every_s=2.0, log_dir=args.log_dir,
                                    sim_link=args.sim_link)
            rss = [(t, v, a) for t, v, a in run["rss"] if v and a]
            if rss:
                skip = max(1, len(rss) // 10)
                first, last = rss[skip], rss[-1]
                vmax = max(v for _, v, _ in rss)
                amax = max(a for _, _, a in rss)
                print(f"[{kind}] RSS over {args.long:.0f} s simulated ({run['wall_s']:.0f} s wall, {run['rtf']:.1f}x): "
                      f"vehicle {first[1] / 1024:.1f} -> {last[1] / 1024:.1f} MB (max {vmax / 1024:.1f}), "
                      f"autopilot {first[2] / 1024:.1f} -> {last[2] / 1024:.1f} MB (max {amax / 1024:.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
