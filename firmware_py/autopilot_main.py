"""``mmc-autopilot``: the flight software on the sim link.

Finds the vehicle at UDP 127.0.0.1:4560+N (announcing itself with HEARTBEATs), then
answers every frame with one HIL_ACTUATOR_CONTROLS (:class:`firmware_py.hil_link.AutopilotLink`).

Link services run after every autopilot step (:data:`firmware_py.hil_link.LinkService`);
:func:`build_services` is where they are assembled: the ground-station links plug in
there, and ``--script`` adds a scripted test flight that needs no ground station.

``--autopilot standin`` (test only) swaps the flight software for :class:`StandInAutopilot`,
a small deterministic hover controller on motion-capture pose and IMU, for exercising the
link while the real stack is unavailable.
"""

from __future__ import annotations

import argparse
import ctypes
import enum
import logging
import math
import sys
from dataclasses import dataclass

from firmware_py.interface.airframe import Airframe, AirframeError, load_airframe, reference_airframe
from firmware_py.interface.hil_codec import ActuatorScale
from firmware_py.interface.ids import (
    API_LOCAL_PORT, API_PORT, EXIT_ERROR, EXIT_OK, EXIT_USAGE, GCS_LOCAL_PORT, GCS_PORT, ID_HIL_STATE_QUATERNION,
    system_id,
)
from firmware_py.interface.messages import ActuatorCommand, SensorFrame
from firmware_py.interface.process import (
    StopRequested, add_link_options, install_stop_handlers, parse_home, pin_cpus, write_stats,
)
from firmware_py.interface.transport import LinkError

from firmware_py.hil_link import AutopilotLink, FlightSoftware, LinkService
from firmware_py.mavlink.signing_options import add_gcs_signing_options, gcs_signing, prepare_gcs_signing

__all__ = ["SCRIPTS", "StandInAutopilot", "TakeoffHoverLand", "add_software_options", "build_services",
           "build_software", "main"]

log = logging.getLogger("mmc-autopilot")



# ---------------------------------------------------------------------------------- scripted flights
class TakeoffHoverLand:
    """Link service flying arm, take-off, hover, land through the commander; then ends the run.

    Timed by vehicle time only. Arming is retried every frame from ``arm_after_s`` on
    (the pre-arm checks wait for the estimator); the run fails if the sequence has not
    completed by ``give_up_s``.

    Parameters
    ----------
    altitude_m : float
        Take-off altitude above home.
    hover_s : float
        Hover time after the take-off completes.
    arm_after_s : float
        First arming attempt.
    give_up_s : float
        Vehicle time by which the vehicle must have landed and disarmed.
    """

    name = "takeoff-hover-land"

    def __init__(self, altitude_m: float = 1.0, hover_s: float = 3.0, arm_after_s: float = 1.0,
                 give_up_s: float = 120.0) -> None:
        self.altitude_m = altitude_m
        self.hover_s = hover_s
        self.arm_after_s = arm_after_s
        self.give_up_s = give_up_s
        self.phase = "wait"
        self._hover_start_s = 0.0

    def __call__(self, software: FlightSoftware, frame: SensorFrame, command: ActuatorCommand) -> None:
        t = frame.time_us * 1e-6
        commander = software.autopilot.commander
        phase = self.phase
        if phase == "done":
            return
        if t > self.give_up_s:
            software.request_finish(f"{self.name}: not completed by t={self.give_up_s:g}s (phase {phase})", ok=False)
            self.phase = "done"
        elif phase == "wait":
            if t >= self.arm_after_s and commander.arm():
                result = commander.takeoff(self.altitude_m)
                if not result:
                    software.request_finish(f"{self.name}: take-off refused: {result.reason}", ok=False)
                    self.phase = "done"
                else:
                    log.info("%s: armed and taking off at t = %.3f s", self.name, t)
                    self.phase = "takeoff"
        elif phase == "takeoff":
            if commander.mode.value == "hold":
                self._hover_start_s = t
                log.info("%s: hovering at t = %.3f s", self.name, t)
                self.phase = "hover"
        elif phase == "hover":
            if t - self._hover_start_s >= self.hover_s:
                result = commander.land()
                if not result:
                    software.request_finish(f"{self.name}: landing refused: {result.reason}", ok=False)
                    self.phase = "done"
                else:
                    log.info("%s: landing at t = %.3f s", self.name, t)
                    self.phase = "land"
        elif phase == "land":
            if not commander.armed:
                software.request_finish(f"{self.name} complete at t={t:.3f}s")
                self.phase = "done"


#: Scripted flights selectable with ``--script``.
SCRIPTS = {TakeoffHoverLand.name: TakeoffHoverLand}


# ---------------------------------------------------------------------------------- stand-in
class _Mode(enum.Enum):
    DISARMED = "disarmed"
    IDLE = "armed-idle"
    TAKEOFF = "takeoff"
    HOLD = "hold"
    LAND = "land"


@dataclass(frozen=True)
class _Result:
    ok: bool
    reason: str = ""

    def __bool__(self) -> bool:
        return self.ok


class _StandInCommander:
    """Just enough of :class:`firmware_py.commander.Commander` for the scripted flights."""

    CLIMB_M_S = 0.5
    DESCENT_M_S = 0.3

    def __init__(self) -> None:
        self.mode = _Mode.DISARMED
        self.ready = False
        self.landed = True
        self.home_d = 0.0
        self.target = (0.0, 0.0, 0.0)
        self.yaw = 0.0
        self.ramp: tuple[float, float, float, float] | None = None  # t0, d0, d1, speed
        self._landed_since: float | None = None
        self.time_s = 0.0

    @property
    def armed(self) -> bool:
        """True unless disarmed."""
        return self.mode is not _Mode.DISARMED

    def arm(self) -> _Result:
        """Arm once the first pose has arrived (rotors at idle)."""
        if self.armed:
            return _Result(True, "already armed")
        if not self.ready:
            return _Result(False, "arming denied: no pose yet")
        self.mode = _Mode.IDLE
        return _Result(True)

    def takeoff(self, altitude_m: float) -> _Result:
        """Climb at CLIMB_M_S to ``altitude_m`` above home, then hold."""
        if not self.armed:
            return _Result(False, "take-off denied: disarmed")
        self.ramp = (self.time_s, self.target[2], self.home_d - altitude_m, self.CLIMB_M_S)
        self.mode = _Mode.TAKEOFF
        self.landed = False
        return _Result(True)

    def land(self) -> _Result:
        """Descend at DESCENT_M_S; disarm 1 s after touching down."""
        if self.mode not in (_Mode.HOLD, _Mode.TAKEOFF):
            return _Result(False, "land denied: not flying")
        self.ramp = (self.time_s, self.target[2], self.home_d + 0.1, self.DESCENT_M_S)
        self.mode = _Mode.LAND
        return _Result(True)

    def reference(self, t: float, d: float, vd: float) -> tuple[tuple[float, float, float], float]:
        """(reference position, reference down speed) at ``t``; runs the mode logic."""
        self.time_s = t
        ref_vd = 0.0
        if self.ramp is not None and self.mode in (_Mode.TAKEOFF, _Mode.LAND):
            t0, d0, d1, speed = self.ramp
            step = min(speed * (t - t0), abs(d1 - d0))
            sign = 1.0 if d1 > d0 else -1.0
            self.target = (self.target[0], self.target[1], d0 + sign * step)
            if step < abs(d1 - d0):
                ref_vd = sign * speed
            elif self.mode is _Mode.TAKEOFF and abs(d - d1) < 0.05 and abs(vd) < 0.1:
                self.mode = _Mode.HOLD
        if self.mode is _Mode.LAND:
            if d > self.home_d - 0.05 and abs(vd) < 0.1:
                if self._landed_since is None:
                    self._landed_since = t
                elif t - self._landed_since >= 1.0:
                    self.mode = _Mode.DISARMED
                    self.landed = True
            else:
                self._landed_since = None
        return self.target, ref_vd


class StandInAutopilot:
    """Test-only deterministic hover controller on motion-capture pose and IMU.

    A complementary position/velocity filter (accelerometer prediction, pose correction),
    the pose attitude propagated with the gyro, and cascaded PD loops: position to tilt
    and thrust, tilt to the moving-mass displacements (CoG offset = torque / thrust),
    heading to the rotor speed difference. Needs a sensor preset with a pose source
    (``mocap``, ``mocap_gps``).

    Parameters
    ----------
    airframe : Airframe, optional
        Nominal airframe.
    """

    def __init__(self, airframe: Airframe | None = None) -> None:
        self.airframe = af = airframe or reference_airframe()
        self.commander = _StandInCommander()
        self.mass_kg = af.total_mass_kg
        self.g = af.gravity_m_s2
        self.inertia = af.hover_inertia_kg_m2()
        self.b = af.thrust_coeff_n_s2 * af.rotor_efficiency
        self.d = af.drag_torque_coeff_n_m_s2 * af.rotor_efficiency
        self.two_mu = 2.0 * af.mass_ratio
        self.travel = af.mass_travel_m
        self.rotor_max = af.rotor_speed_max_rad_s
        self.hover = af.hover_rotor_speed_rad_s
        self.pos = [0.0, 0.0, 0.0]
        self.vel = [0.0, 0.0, 0.0]
        self.q = (1.0, 0.0, 0.0, 0.0)
        self.alt_integral = 0.0
        self._last_us: int | None = None
        self.command = ActuatorCommand((0.0, 0.0), (0.0, 0.0), armed=False)

    def _estimate(self, frame: SensorFrame, dt: float) -> None:
        w, x, y, z = self.q
        if self.commander.ready:
            gx, gy, gz = frame.gyro_frd_rad_s
            h = 0.5 * dt
            w, x, y, z = (w - h * (x * gx + y * gy + z * gz), x + h * (w * gx + y * gz - z * gy),
                          y + h * (w * gy - x * gz + z * gx), z + h * (w * gz + x * gy - y * gx))
            fx, fy, fz = frame.accel_frd_m_s2
            an = (1 - 2 * (y * y + z * z)) * fx + 2 * (x * y - w * z) * fy + 2 * (x * z + w * y) * fz
            ae = 2 * (x * y + w * z) * fx + (1 - 2 * (x * x + z * z)) * fy + 2 * (y * z - w * x) * fz
            ad = 2 * (x * z - w * y) * fx + 2 * (y * z + w * x) * fy + (1 - 2 * (x * x + y * y)) * fz + self.g
            for i, a in enumerate((an, ae, ad)):
                self.pos[i] += self.vel[i] * dt + 0.5 * a * dt * dt
                self.vel[i] += a * dt
        pose = frame.pose
        if pose is not None:
            w, x, y, z = pose.quaternion_wxyz
            if not self.commander.ready:
                self.pos = list(pose.position_ned_m)
                self.commander.ready = True
            else:
                for i, p in enumerate(pose.position_ned_m):
                    r = p - self.pos[i]
                    self.pos[i] += 0.15 * r
                    self.vel[i] += 1.5 * r
        norm = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
        self.q = (w * norm, x * norm, y * norm, z * norm)

    def step(self, frame: SensorFrame) -> ActuatorCommand:
        """One frame: estimate, run the mode logic, control."""
        t_us = frame.time_us
        dt = 0.004 if self._last_us is None else max(1e-6, (t_us - self._last_us) * 1e-6)
        self._last_us = t_us
        self._estimate(frame, dt)
        c = self.commander
        if not c.ready:
            return self.command
        w, x, y, z = self.q
        roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
        pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
        yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        if c.mode is not _Mode.DISARMED:
            ref, ref_vd = c.reference(t_us * 1e-6, self.pos[2], self.vel[2])
        if c.mode is _Mode.DISARMED:
            c.target = tuple(self.pos)
            c.home_d = self.pos[2]
            c.yaw = yaw
            self.alt_integral = 0.0
            self.command = ActuatorCommand((0.0, 0.0), (0.0, 0.0), armed=False)
            return self.command
        if c.mode is _Mode.IDLE:
            idle = 0.3 * self.hover
            self.command = ActuatorCommand((idle, idle), (0.0, 0.0), armed=True)
            return self.command
        pn, pe, pd = self.pos
        vn, ve, vd = self.vel
        a_n = 1.0 * (ref[0] - pn) - 1.6 * vn
        a_e = 1.0 * (ref[1] - pe) - 1.6 * ve
        err_d = ref[2] - pd
        self.alt_integral = max(-0.5, min(0.5, self.alt_integral + err_d * dt))
        a_d = 3.0 * err_d + 0.6 * self.alt_integral + 3.0 * (ref_vd - vd)
        tilt = max(0.7, math.cos(roll) * math.cos(pitch))
        thrust = max(0.0, min(self.mass_kg * (self.g - a_d) / tilt, 2.0 * self.b * self.rotor_max ** 2))
        cy, sy = math.cos(yaw), math.sin(yaw)
        ax_b = cy * a_n + sy * a_e
        ay_b = -sy * a_n + cy * a_e
        lim = 0.15
        pitch_ref = max(-lim, min(lim, -ax_b / self.g))
        roll_ref = max(-lim, min(lim, ay_b / self.g))
        p_, q_, r_ = frame.gyro_frd_rad_s
        ixx, iyy, izz = self.inertia
        tau_x = ixx * (9.0 * (roll_ref - roll) - 4.5 * p_)
        tau_y = iyy * (9.0 * (pitch_ref - pitch) - 4.5 * q_)
        yaw_err = math.atan2(math.sin(c.yaw - yaw), math.cos(c.yaw - yaw))
        tau_z = izz * (2.0 * yaw_err - 1.5 * r_)
        if c.landed or thrust < 0.3 * self.mass_kg * self.g:
            chi = ups = 0.0
        else:
            ups = max(-self.travel, min(self.travel, tau_x / thrust / self.two_mu))
            chi = max(-self.travel, min(self.travel, -tau_y / thrust / self.two_mu))
        s1 = max(0.0, 0.5 * (thrust / self.b - tau_z / self.d))
        s2 = max(0.0, 0.5 * (thrust / self.b + tau_z / self.d))
        self.command = ActuatorCommand((math.sqrt(s1), math.sqrt(s2)), (chi, ups), armed=True)
        return self.command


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
    return services


class TruthForwarder:
    """Forwards the vehicle's ground truth (HIL_STATE_QUATERNION) to the ground-station links.

    SITL only, for logs and metrics (as a simulator's ground-truth topic): the ground
    station records it next to the estimate. Sent once per new truth sample.
    """

    def __init__(self, service, software: FlightSoftware) -> None:
        self.service = service
        self.software = software
        self._last_us = -1

    def __call__(self, software: FlightSoftware, frame: SensorFrame, command: ActuatorCommand) -> None:
        values = software.truth_message
        if values is None or values[0] == self._last_us:
            return
        self._last_us = values[0]
        self.service.queue_wire(ID_HIL_STATE_QUATERNION, values)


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
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return parser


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
        software = build_software(args, airframe, home)
    except Exception as exc:  # the stack is built by other modules: report whatever stops it
        log.error("cannot build the flight software (%s: %s)", type(exc).__name__, exc)
        return EXIT_ERROR
    release_free_memory()
    links = [s for s in software.services if not isinstance(s, tuple(SCRIPTS.values()))]
    if not links:
        log.info("no ground-station link services registered")
    try:
        link = AutopilotLink(software, ActuatorScale.from_airframe(airframe), args.instance, home, args.vehicle_port,
                             args.bind_port, args.peer_timeout, args.start_timeout, args.spin[0],
                             args.test_drop_rate, args.test_drop_seed, spin_adaptive=args.spin[1])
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
    finally:
        link.close()
        software.close()
    stats = link.stats.as_dict()
    log.info("%d frames; link: %s", link.frames, ", ".join(f"{k} {v}" for k, v in stats.items() if v))
    write_stats(args.stats_json, {
        "program": "mmc-autopilot", "exit": status, "message": link.message, "frames": link.frames,
        "last_time_usec": link.last_time_usec, "finished": software.finish_reason, "link": stats,
        "address": list(link.address),
    })
    return status


if __name__ == "__main__":
    sys.exit(main())
