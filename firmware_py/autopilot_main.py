"""``mmc-autopilot``: the flight software on the sim link.

Finds the vehicle at UDP 127.0.0.1:4560+N (announcing itself with HEARTBEATs), then
answers every frame with one HIL_ACTUATOR_CONTROLS (:class:`firmware_py.hil_link.AutopilotLink`).

Link services run after every autopilot step (:data:`firmware_py.hil_link.LinkService`);
:func:`build_services` is where they are assembled: the ground-station links plug in
there, and ``--script`` adds a scripted test flight that needs no ground station
(:mod:`firmware_py.scripts`).

``--autopilot standin`` (test only) swaps the flight software for
:class:`firmware_py.standin.StandInAutopilot`, a small deterministic hover controller on
motion-capture pose and IMU, for exercising the link while the real stack is unavailable.

This module is the program only: its options, the software and services they describe
(:func:`build_software`, :func:`build_services`) and :func:`main`.
"""

from __future__ import annotations

import argparse
import ctypes
import logging
import sys

from firmware_py.interface.airframe import Airframe, AirframeError, load_airframe, reference_airframe
from firmware_py.interface.hil_codec import ActuatorScale
from firmware_py.interface.ids import (
    API_LOCAL_PORT, API_PORT, EXIT_ERROR, EXIT_OK, EXIT_USAGE, GCS_LOCAL_PORT, GCS_PORT, ID_HIL_STATE_QUATERNION,
    system_id,
)
from firmware_py.interface.messages import ActuatorCommand, SensorFrame
from firmware_py.interface.process import (
    StopRequested, adaptive_placement, add_link_options, add_scenario_options, install_stop_handlers, parse_home,
    pin_cpus, scenario_conflicts, write_stats,
)
from firmware_py.interface.transport import SIM_LINKS, LinkError, describe_address

from firmware_py.hil_link import AutopilotLink, FlightSoftware, LinkService
from firmware_py.mavlink.signing_options import add_gcs_signing_options, gcs_signing, prepare_gcs_signing
from firmware_py.scripts import SCRIPTS
from firmware_py.standin import StandInAutopilot

__all__ = ["TruthForwarder", "add_software_options", "build_parser", "build_services", "build_software",
           "main", "release_free_memory"]

log = logging.getLogger("mmc-autopilot")


# ---------------------------------------------------------------------------------- assembly
def add_software_options(parser: argparse.ArgumentParser) -> None:
    """The options that describe the flight software (shared with ``mmc-sitl``)."""
    parser.add_argument("--controller", choices=("lqr", "paper"), help="position controller (default: SYS_CTRL_MODE)")
    parser.add_argument("--script", choices=sorted(SCRIPTS), help="fly this scripted test sequence, then end the run")
    parser.add_argument("--script-alt", type=float, default=1.0, help="take-off altitude of the script (m)")
    parser.add_argument("--script-hover", type=float, default=3.0, help="hover time of the script (s)")
    parser.add_argument("--script-give-up", type=float, default=120.0,
                        help="vehicle time (s) by which the script must have completed")
    parser.add_argument("--autopilot", choices=("real", "standin"), default="real",
                        help="TEST ONLY 'standin': a deterministic mocap hover controller instead of firmware_py")
    parser.add_argument("--gcs-port", type=int, help="ground-station UDP port (default 14550; for the GCS links)")
    parser.add_argument("--api-port", type=int, help="offboard API UDP port (default 14540 + N; for the GCS links)")
    parser.add_argument("--no-gcs", action="store_true", help="run without the ground-station links")
    parser.add_argument("--param-file", help="JSON file the parameters persist to across restarts "
                                             "(default: none, every run starts from the declared defaults)")
    parser.add_argument("--log-dir", help="write a ULog flight log per armed flight into this folder "
                                          "(SDLOG_MODE, SDLOG_PROFILE, SDLOG_RATE; default: no flight log)")
    add_gcs_signing_options(parser)


def build_services(args: argparse.Namespace, software: FlightSoftware) -> list[LinkService]:
    """The link services of this run, in the order they are called each step.

    This is the hook for the ground-station links: they are built here from ``args``
    (``instance``, ``gcs_port``, ``api_port`` = 14540 + instance already) and appended to
    the list as callables ``service(software, frame, command)``, e.g. a wrapper calling
    ``GcsService.poll(time.monotonic(), frame)`` whose ``close()`` closes the links.
    """
    services: list[LinkService] = []
    if args.script:
        services.append(SCRIPTS[args.script](altitude_m=args.script_alt, hover_s=args.script_hover,
                                             give_up_s=args.script_give_up))
    if args.autopilot == "real" and not args.no_gcs:
        from firmware_py.mavlink import GcsService, LinkConfig

        i = getattr(args, "instance", 0) or 0
        gcs_port = args.gcs_port if args.gcs_port is not None else GCS_PORT
        api_port = args.api_port if args.api_port is not None else API_PORT + i
        links = [LinkConfig("gcs", ("127.0.0.1", GCS_LOCAL_PORT + i), ("127.0.0.1", gcs_port),
                            signing=gcs_signing(args, i)),
                 LinkConfig("api", ("127.0.0.1", API_LOCAL_PORT + i), ("127.0.0.1", api_port))]
        service = GcsService(software.autopilot, links, instance=i)
        services.append(TruthForwarder(service, software))  # queues the truth for the service's poll
        services.append(service)
    if args.autopilot == "real" and getattr(args, "log_dir", None):
        from firmware_py.logger import FlightLogger

        info = {"airframe_file": args.airframe} if getattr(args, "airframe", None) else None
        services.append(FlightLogger(args.log_dir, software.autopilot, system_id(getattr(args, "instance", 0) or 0),
                                     info=info))
    return services


class TruthForwarder:
    """Forwards the vehicle's ground truth (HIL_STATE_QUATERNION) to the ground-station links that ask.

    SITL only, for logs and metrics (as a simulator's ground-truth topic): the ground
    station's recorder asks for it (MAV_CMD_SET_MESSAGE_INTERVAL) and records it next to the
    estimate. Each new truth sample goes to the links that asked, at most once per their
    interval; while no link asked, the truth is not even encoded.
    """

    def __init__(self, service, software: FlightSoftware) -> None:
        self.service = service
        self.software = software
        self._last_us = -1

    def __call__(self, software: FlightSoftware, frame: SensorFrame, command: ActuatorCommand) -> None:
        telemetry = self.service.telemetry
        if ID_HIL_STATE_QUATERNION not in telemetry.forwarding:
            return
        values = software.truth_message
        if values is None or values[0] == self._last_us:
            return
        self._last_us = values[0]
        links = telemetry.forward_links(ID_HIL_STATE_QUATERNION, values[0])
        if links:
            self.service.queue_wire(ID_HIL_STATE_QUATERNION, values, links)


def build_software(args: argparse.Namespace, airframe: Airframe, home) -> FlightSoftware:
    """The flight software (autopilot and services) described by the options.

    Raises
    ------
    ImportError, ValueError
        If the autopilot stack cannot be built.
    """
    if args.autopilot == "standin":
        autopilot = StandInAutopilot(airframe)
    else:
        from firmware_py.autopilot import Autopilot

        from firmware_py.params import ParamStore

        params = ParamStore(path=args.param_file) if getattr(args, "param_file", None) else None
        autopilot = Autopilot(airframe=airframe, params=params, home=home, controller=args.controller)
        from firmware_py.interface.faults import AUTOPILOT_UNITS, parse_faults

        autopilot.failures.schedule([f for f in parse_faults(getattr(args, "fault", ())) if f.unit in AUTOPILOT_UNITS])
    software = FlightSoftware(autopilot)
    software.services.extend(build_services(args, software))
    return software


def release_free_memory() -> None:
    """Give the heap freed since start-up (imports, the LQR design) back to the system.

    glibc's ``malloc_trim``: about 2 MB of the autopilot's resident set, against its
    150 MB budget (issue 4). Elsewhere a no-op.
    """
    try:
        ctypes.CDLL(None).malloc_trim(0)
    except (OSError, AttributeError):
        pass


def build_parser() -> argparse.ArgumentParser:
    """Command line of ``mmc-autopilot``."""
    parser = argparse.ArgumentParser(prog="mmc-autopilot", description=__doc__.split("\n\n")[0].replace("``", ""))
    parser.add_argument("--airframe", help="airframe TOML file (default: the reference airframe)")
    parser.add_argument("--home", default="47.397742,8.545594,488.0", help="home lat,lon,alt (deg, deg, m AMSL)")
    add_software_options(parser)
    add_link_options(parser)
    parser.add_argument("--vehicle-port", type=int, help="override the vehicle's sim port (default 4560 + instance)")
    parser.add_argument("--bind-port", type=int, default=0, help="local sim-link port (default: any free port)")
    parser.add_argument("--sim-link", choices=SIM_LINKS, default="udp",
                        help="reach the vehicle on its UDP port (default) or on the unix socket named after it "
                             "(unix: Linux only, cheaper per frame; mmc-sitl's default)")
    add_scenario_options(parser)
    parser.add_argument("--fault", action="append", default=[], metavar="UNIT[N]:TYPE@T",
                        help="a fault of the autopilot's own units at vehicle time T s: battery:wrong@30, "
                             "link:off@20 (repeatable; the vehicle's units go to mmc-vehicle; docs/faults.md)")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return parser


#: The options a scenario describes itself (with their defaults): refused next to ``--scenario``.
SCENARIO_DESCRIBES = {"--airframe": None, "--controller": None, "--script": None, "--autopilot": "real", "--fault": []}


def build_scenario(args: argparse.Namespace, home) -> tuple[FlightSoftware, Airframe]:
    """The flight software of ``--scenario`` (its script first, then the ground-station links) and its airframe.

    Raises
    ------
    ValueError
        For a bad scenario or options it describes itself.
    """
    from firmware_py.interface.scenario import Scenario
    from firmware_py.scenario_flight import build_scenario_software

    problem = scenario_conflicts(args, SCENARIO_DESCRIBES)
    if problem:
        raise ValueError(problem)
    scenario = Scenario.load(args.scenario)
    software = build_scenario_software(scenario, home, record_path=args.record)
    software.services.extend(build_services(args, software))
    return software, scenario.design_airframe()


def main(argv: list[str] | None = None) -> int:
    """Run ``mmc-autopilot``; returns the exit status (see :mod:`firmware_py.interface.ids`)."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s mmc-autopilot %(levelname)s: %(message)s", stream=sys.stderr)
    try:
        system_id(args.instance)
        pin_cpus(args.cpu)
        airframe = load_airframe(args.airframe) if args.airframe else reference_airframe()
        home = parse_home(args.home)
        signing_note = prepare_gcs_signing(args, args.instance)
        problem = scenario_conflicts(args, SCENARIO_DESCRIBES)
        if problem:
            raise ValueError(problem)
    except (AirframeError, LinkError, ValueError) as exc:
        log.error("%s", exc)
        return EXIT_USAGE
    if signing_note:
        log.info("%s", signing_note)
    if args.gcs_port is None:
        args.gcs_port = GCS_PORT
    if args.api_port is None:
        args.api_port = API_PORT + args.instance
    try:
        if args.scenario:
            software, airframe = build_scenario(args, home)
        else:
            software = build_software(args, airframe, home)
    except ValueError as exc:  # a bad scenario, named in the message
        log.error("%s", exc)
        return EXIT_USAGE
    except Exception as exc:  # the stack is built by other modules: report whatever stops it
        log.error("cannot build the flight software (%s: %s)", type(exc).__name__, exc)
        return EXIT_ERROR
    script = software.services[0] if args.scenario else None
    release_free_memory()
    links = [s for s in software.services if not isinstance(s, tuple(SCRIPTS.values())) and s is not script]
    if not links:
        log.info("no ground-station link services registered")
    try:
        link = AutopilotLink(software, ActuatorScale.from_airframe(airframe), args.instance, home, args.vehicle_port,
                             args.bind_port, args.peer_timeout, args.start_timeout, args.spin[0],
                             args.test_drop_rate, args.test_drop_seed, spin_adaptive=args.spin[1],
                             sim_link=args.sim_link)
        link.placement = adaptive_placement(args, 1, link.endpoint)
    except (LinkError, ValueError) as exc:
        log.error("%s", exc)
        return EXIT_USAGE
    install_stop_handlers()
    status = EXIT_ERROR
    try:
        status = link.run()
        if status == EXIT_OK and software.finished and not software.finish_ok:
            status = EXIT_ERROR
            link.message = f"run failed: {software.finish_reason}"
    except StopRequested as exc:
        status = EXIT_OK
        link.message = f"stopped by {exc}"
        log.info("%s", link.message)
        link.notify(False, f"autopilot stopped by {exc}")
    except Exception as exc:  # a fault in the flight software: tell the vehicle at once, then fail
        status = EXIT_ERROR
        link.message = f"flight software failed: {type(exc).__name__}: {exc}"
        log.exception("%s", link.message)
        link.notify(False, f"autopilot error: {type(exc).__name__}")
        if script is not None:
            script.error = f"{type(exc).__name__}: {exc}"
    finally:
        link.close()
        software.close()
    stats = link.stats.as_dict()
    log.info("%d frames; link: %s", link.frames, ", ".join(f"{k} {v}" for k, v in stats.items() if v))
    write_stats(args.stats_json, {
        "program": "mmc-autopilot", "exit": status, "message": link.message, "frames": link.frames,
        "last_time_usec": link.last_time_usec, "finished": software.finish_reason, "link": stats,
        "address": describe_address(link.address),
    })
    return status


if __name__ == "__main__":
    sys.exit(main())
