"""The autopilot end of the HIL link: frames in, one HIL_ACTUATOR_CONTROLS out per frame.

:class:`FlightSoftware` is the autopilot plus its *link services* (ground-station links,
scripted test sequences, loggers): one :meth:`FlightSoftware.step` per sensor frame, the
same call in-process and behind the socket. :class:`AutopilotLink` serves the sim link
(docs/protocol.md): it announces itself with HEARTBEATs until the vehicle streams,
rebuilds each :class:`~firmware_py.interface.messages.SensorFrame` exactly, steps the flight software
once per new ``time_usec``, answers duplicates from a cache (the vehicle re-sends when an
answer is lost) and gives up with a logged error when the vehicle falls silent.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Callable, Iterable

from pymavlink.dialects.v20 import common as mavlink2

from firmware_py.interface.framing import DatagramParser, LinkStats, Packer
from firmware_py.interface.geodesy import Home
from firmware_py.interface.hil_codec import (
    ActuatorScale, HilTruth, command_message, failure_message, frame_from_messages, heartbeat_message,
    heartbeat_status, notice_messages, statustext_text, truth_from_message, truth_message,
)
from firmware_py.interface.ids import (
    AUTOPILOT_COMPONENT, EXIT_OK, EXIT_PEER_ABORTED, EXIT_PEER_TIMEOUT, ID_ACTUATOR_OUTPUT_STATUS,
    ID_ATT_POS_MOCAP, ID_HEARTBEAT, ID_HIL_GPS, ID_HIL_SENSOR, ID_HIL_STATE_QUATERNION, ID_STATUSTEXT,
    VEHICLE_COMPONENT, sim_port, system_id,
)
from firmware_py.interface.messages import ActuatorCommand, AutopilotLike, SensorFrame, TruthState
from firmware_py.interface.transport import DatagramEndpoint, describe_address, sim_address

__all__ = ["AutopilotLink", "FlightSoftware", "LinkService"]

log = logging.getLogger(__name__)


#: A link service: called as ``service(software, frame, command)`` after every autopilot
#: step, in registration order. It may make requests to ``software.autopilot`` (they act
#: from the next step on), read ``software.truth`` (logs only) and end the run with
#: ``software.request_finish``; a ``close()`` method, if any, is called at exit.
#: Ground-station links are link services.
LinkService = Callable[["FlightSoftware", SensorFrame, ActuatorCommand], None]


class FlightSoftware:
    """The autopilot and its link services, stepped once per sensor frame.

    Behind the link, the answer goes out between :meth:`control` and :meth:`serve`, so the
    services (telemetry, scripts) run while the vehicle computes its physics. A request to
    end the run made by a service in frame k therefore travels with the answer to frame
    k + 1, in both modes (see ``InProcessPeer`` of :mod:`sitl.vehicle_main`).

    Parameters
    ----------
    autopilot : AutopilotLike
        Usually :class:`firmware_py.autopilot.Autopilot`.
    services : iterable of LinkService, optional
    """

    def __init__(self, autopilot: AutopilotLike, services: Iterable[LinkService] = ()) -> None:
        self.autopilot = autopilot
        self.services: list[LinkService] = list(services)
        self._truth_message: tuple | None = None
        self._truth_state: TruthState | None = None  # in-process: encoded on first read
        self._truth: HilTruth | None = None
        self._truth_home: Home | None = None
        #: Set by :meth:`request_finish`: the reason the run ends, else None.
        self.finish_reason: str | None = None
        self.finish_ok = True
        self.frames = 0
        self._frame: SensorFrame | None = None
        self._command: ActuatorCommand | None = None
        #: Vehicle faults accepted by the autopilot's failure injection, sent with this step's answer
        #: (firmware_py.interface.faults): requests of the services of step k travel with answer k + 1.
        self.fault_requests: list = []
        self._failures = getattr(autopilot, "failures", None)

    @property
    def truth_message(self) -> tuple | None:
        """The wire values of the vehicle's latest HIL_STATE_QUATERNION, or None.

        Forwarded to the ground station in SITL; :func:`firmware_py.interface.framing.pymavlink_message` makes a
        message of them.
        """
        if self._truth_state is not None:
            self._truth_message = truth_message(self._truth_state, self._truth_home)[1]
            self._truth_state = None
        return self._truth_message

    @property
    def truth(self) -> HilTruth | None:
        """Latest ground truth from the vehicle, for logs only (decoded on first use)."""
        if self._truth is None:
            values = self.truth_message
            if values is not None:
                self._truth = truth_from_message(values, self._truth_home)
        return self._truth

    def receive_truth(self, values: tuple, home: Home) -> None:
        """Take the wire values of a HIL_STATE_QUATERNION (positions decoded about ``home``)."""
        self._truth_message = values
        self._truth_state = None
        self._truth_home = home
        self._truth = None

    def receive_truth_state(self, truth: TruthState, home: Home) -> None:
        """Take the vehicle's ground truth in this process (the in-process peer).

        Encoded as :meth:`receive_truth` would receive it, on the first read of
        :attr:`truth_message`: nothing is spent on it while nobody reads it.
        """
        self._truth_state = truth
        self._truth_home = home
        self._truth = None

    @property
    def finished(self) -> bool:
        """True once a service asked to end the run."""
        return self.finish_reason is not None

    def request_finish(self, reason: str, ok: bool = True) -> None:
        """End the run after the current step (``ok`` False: the run failed)."""
        if self.finish_reason is None:
            self.finish_reason = reason
            self.finish_ok = ok
            (log.info if ok else log.error)("run finished: %s", reason)

    def control(self, frame: SensorFrame) -> ActuatorCommand:
        """Step the autopilot alone on one frame; return its command."""
        self.frames += 1
        self._frame = frame
        self._command = self.autopilot.step(frame)
        failures = self._failures
        if failures is not None and (failures.outbox or self.fault_requests):
            self.fault_requests = failures.take_outbox()
        return self._command

    def serve(self) -> None:
        """Run every link service on the last frame and command."""
        for service in self.services:
            service(self, self._frame, self._command)

    def step(self, frame: SensorFrame) -> ActuatorCommand:
        """:meth:`control` then :meth:`serve`: the whole step, for in-process use."""
        command = self.control(frame)
        self.serve()
        return command

    def close(self) -> None:
        """Close every service that has a ``close()`` (sockets of the ground-station links)."""
        for service in self.services:
            close = getattr(service, "close", None)
            if close is not None:
                try:
                    close()
                except Exception:  # closing must not hide the outcome of the run
                    log.exception("closing link service %r failed", service)


class AutopilotLink:
    """Serve the sim link for one :class:`FlightSoftware`.

    Parameters
    ----------
    software : FlightSoftware
    scale : ActuatorScale
        Full scale of the normalised actuator channels (the nominal airframe's).
    instance : int
        Instance N: the vehicle is at UDP 127.0.0.1:4560+N, system id 1+N.
    home : Home, optional
        For decoding the ground truth positions.
    vehicle_port : int, optional
        Overrides the vehicle's port.
    bind_port : int
        Local port (0: any free port).
    timeout_s : float
        Wall-clock time without a frame after which the vehicle is declared gone.
    start_timeout_s : float
        Wall-clock time to wait for the first frame.
    spin_s, spin_adaptive : float, bool
        Busy-poll time of each receive, and whether only while the vehicle answers within
        it (see :class:`firmware_py.interface.transport.DatagramEndpoint`).
    drop_rate, drop_seed : float, int
        Test only: injected loss of outgoing datagrams.
    sim_link : {"udp", "unix"}
        How to reach the vehicle: its UDP port, or the unix socket named after it (the
        vehicle serves both; see :mod:`firmware_py.interface.transport`).
    """

    HEARTBEAT_PERIOD_S = 0.1

    def __init__(self, software: FlightSoftware, scale: ActuatorScale, instance: int = 0, home: Home | None = None,
                 vehicle_port: int | None = None, bind_port: int = 0, timeout_s: float = 1.5,
                 start_timeout_s: float = 30.0, spin_s: float = 0.0, drop_rate: float = 0.0,
                 drop_seed: int = 0, spin_adaptive: bool = False, sim_link: str = "udp") -> None:
        for name, value in (("timeout_s", timeout_s), ("start_timeout_s", start_timeout_s)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be positive, got {value!r}")
        self.software = software
        self.scale = scale
        self.instance = instance
        self.home = home or Home()
        self.system = system_id(instance)
        self.vehicle = sim_address(sim_link, sim_port(instance) if vehicle_port is None else vehicle_port)
        self.timeout_s = timeout_s
        self.start_timeout_s = start_timeout_s
        self.stats = LinkStats()
        self.packer = Packer(self.system, AUTOPILOT_COMPONENT)
        self.parser = DatagramParser(
            self.system, VEHICLE_COMPONENT,
            (ID_HIL_SENSOR, ID_HIL_GPS, ID_ATT_POS_MOCAP, ID_ACTUATOR_OUTPUT_STATUS, ID_HIL_STATE_QUATERNION,
             ID_HEARTBEAT, ID_STATUSTEXT),
            self.stats,
        )
        self.endpoint = DatagramEndpoint(bind_port, self.stats, spin_s, drop_rate, drop_seed, spin_adaptive,
                                         kind=sim_link)
        self.address = self.endpoint.address
        self.last_time_usec = -1
        self.frames = 0
        #: An :class:`~firmware_py.interface.placement.AdaptivePlacement` told of every frame, or None.
        self.placement = None
        self.message = ""
        self._cached = b""
        self._peer_text = ""
        self._fresh = False

    # ------------------------------------------------------------------ run
    def run(self) -> int:
        """Serve until the vehicle ends the run, aborts or falls silent.

        Returns
        -------
        int
            Exit status: 0 when the run ended normally, :data:`~firmware_py.interface.ids.EXIT_PEER_TIMEOUT`
            when the vehicle fell silent, :data:`~firmware_py.interface.ids.EXIT_PEER_ABORTED` when it
            aborted; :attr:`message` says why.
        """
        clock = time.perf_counter
        heartbeat = self.packer.pack([heartbeat_message(AUTOPILOT_COMPONENT, mavlink2.MAV_STATE_STANDBY)])
        log.info("autopilot on %s, looking for the vehicle at %s (system id %d)",
                 describe_address(self.address), describe_address(self.vehicle), self.system)
        start = clock()
        last_frame = start
        next_heartbeat = start
        while True:
            now = clock()
            if self.frames == 0:
                if now >= next_heartbeat:
                    self.endpoint.send(heartbeat, self.vehicle)
                    next_heartbeat = now + self.HEARTBEAT_PERIOD_S
                wait = min(next_heartbeat, start + self.start_timeout_s) - now
            else:
                wait = last_frame + self.timeout_s - now
            got = self.endpoint.receive(max(0.0, wait))
            if got is not None:
                status = self._handle(*got)
                if status is not None:
                    return status
                if self._fresh:
                    last_frame = clock()
            now = clock()
            if self.frames == 0 and now >= start + self.start_timeout_s:
                self.message = (f"no frame from the vehicle at {describe_address(self.vehicle)} within "
                                f"{self.start_timeout_s:g} s: is mmc-vehicle running with -i {self.instance}?")
                log.error("%s", self.message)
                return EXIT_PEER_TIMEOUT
            if self.frames and now >= last_frame + self.timeout_s:
                if self.software.finished:
                    self.message = "run finished; the vehicle did not confirm the end"
                    log.warning("%s", self.message)
                    return EXIT_OK
                self.message = (f"vehicle at {describe_address(self.vehicle)} stopped sending: no HIL_SENSOR "
                                f"for {self.timeout_s:g} s wall clock after the frame of "
                                f"t = {self.last_time_usec * 1e-6:.3f} s (time_usec {self.last_time_usec})")
                log.error("%s", self.message)
                return EXIT_PEER_TIMEOUT

    def _handle(self, data: bytes, address: tuple[str, int]) -> int | None:
        self._fresh = False
        msgs = self.parser.parse(data)
        if not msgs:
            return None
        if address != self.vehicle:
            self.stats.foreign_source += 1
            return None
        sensor = feedback = gps = pose = truth = None
        for msg_id, values in msgs:
            if msg_id == ID_HIL_SENSOR:
                sensor = values
            elif msg_id == ID_ACTUATOR_OUTPUT_STATUS:
                feedback = values
            elif msg_id == ID_HIL_GPS:
                gps = values
            elif msg_id == ID_ATT_POS_MOCAP:
                pose = values
            elif msg_id == ID_HIL_STATE_QUATERNION:
                truth = values
            elif msg_id == ID_STATUSTEXT:
                self._peer_text = statustext_text(values)
            elif msg_id == ID_HEARTBEAT:
                status = heartbeat_status(values)
                if status == mavlink2.MAV_STATE_POWEROFF:
                    self.message = f"vehicle ended the run: {self._peer_text or 'no reason given'}"
                    log.info("%s", self.message)
                    return EXIT_OK
                if status == mavlink2.MAV_STATE_FLIGHT_TERMINATION:
                    self.message = f"vehicle aborted the run: {self._peer_text or 'no reason given'}"
                    log.error("%s", self.message)
                    return EXIT_PEER_ABORTED
        if sensor is None:
            if feedback is not None or gps is not None or pose is not None:
                self.stats.incomplete += 1
            return None
        t = sensor[0]
        if t == self.last_time_usec:
            self.stats.duplicates += 1
            self.stats.resent += 1
            self._fresh = True
            self.endpoint.send(self._cached, self.vehicle)
            return None
        if t < self.last_time_usec:
            self.stats.stale += 1
            return None
        if feedback is None or feedback[0] != t:
            self.stats.incomplete += 1
            return None
        frame = frame_from_messages(sensor, feedback, gps, pose)
        software = self.software
        if truth is not None:
            software.receive_truth(truth, self.home)
        if self.frames == 0:
            log.info("vehicle streaming: first frame at t = %.3f s", t * 1e-6)
        command = software.control(frame)
        out = [command_message(command, t, self.scale)]
        for fault in software.fault_requests:
            out.append(failure_message(fault, self.system))
        if software.finished:
            out += notice_messages(AUTOPILOT_COMPONENT, software.finish_ok, software.finish_reason)
        self._cached = self.packer.pack(out)
        self.endpoint.send(self._cached, self.vehicle)
        self.last_time_usec = t
        self.frames += 1
        self._fresh = True
        if self.placement is not None:
            self.placement.frame(t)
        software.serve()
        return None

    def notify(self, finished: bool, text: str, repeats: int = 3) -> None:
        """Tell the vehicle the run ended (``finished``) or is aborted; sent a few times."""
        data = self.packer.pack(notice_messages(AUTOPILOT_COMPONENT, finished, text))
        for _ in range(repeats):
            self.endpoint.send(data, self.vehicle)

    def close(self) -> None:
        """Close the socket."""
        self.endpoint.close()
