"""The vehicle end of the lockstep: send a frame, wait for its answer, recover losses (docs/protocol.md)."""

from __future__ import annotations

import logging
import math
import select
import time
from typing import Callable, Sequence

from pymavlink.dialects.v20 import common as mavlink2

from firmware_py.interface.faults import FaultError, fault_from_command
from firmware_py.interface.framing import DatagramParser, LinkStats, Packer
from firmware_py.interface.hil_codec import heartbeat_status, notice_messages, statustext_text
from firmware_py.interface.ids import (
    AUTOPILOT_COMPONENT, ID_COMMAND_LONG, ID_HEARTBEAT, ID_HIL_ACTUATOR_CONTROLS, ID_STATUSTEXT, VEHICLE_COMPONENT,
    sim_port, system_id,
)
from firmware_py.interface.transport import (
    UNIX_AVAILABLE, DatagramEndpoint, LinkError, LinkTimeout, PeerAborted, describe_address,
)

__all__ = ["VehicleLink"]

log = logging.getLogger(__name__)


class VehicleLink:
    """The vehicle end of the lockstep: send a frame, wait for its answer, recover losses.

    Parameters
    ----------
    instance : int
        Instance number N: binds UDP 127.0.0.1:4560+N, expects system id 1+N.
    port : int, optional
        Overrides the sim port (0: any free port, for tests).
    resend_s : float
        Wall-clock time after which an unanswered frame is sent again.
    timeout_s : float
        Wall-clock time without the answer after which the autopilot is declared gone.
    start_timeout_s : float
        Wall-clock time to wait for the autopilot's first heartbeat.
    spin_s, spin_adaptive : float, bool
        Busy-poll time of each receive, and whether only while the peer answers within it
        (see :class:`DatagramEndpoint`).
    drop_rate, drop_seed : float, int
        Test only: injected loss of outgoing datagrams.
    unix : bool
        Also serve the unix socket named after the port (default: where the platform has
        one); the link goes on over whichever socket the autopilot's first heartbeat came on.
    """

    def __init__(self, instance: int = 0, port: int | None = None, resend_s: float = 0.005,
                 timeout_s: float = 1.5, start_timeout_s: float = 30.0, spin_s: float = 0.0, drop_rate: float = 0.0,
                 drop_seed: int = 0, spin_adaptive: bool = False, unix: bool = UNIX_AVAILABLE) -> None:
        for name, value in (("resend_s", resend_s), ("timeout_s", timeout_s), ("start_timeout_s", start_timeout_s)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be positive, got {value!r}")
        self.instance = instance
        self.system = system_id(instance)
        self.resend_s = resend_s
        self.timeout_s = timeout_s
        self.start_timeout_s = start_timeout_s
        self.stats = LinkStats()
        self.packer = Packer(self.system, VEHICLE_COMPONENT)
        self.parser = DatagramParser(self.system, AUTOPILOT_COMPONENT,
                                     (ID_HIL_ACTUATOR_CONTROLS, ID_HEARTBEAT, ID_STATUSTEXT, ID_COMMAND_LONG),
                                     self.stats)
        self.endpoint = DatagramEndpoint(sim_port(instance) if port is None else port, self.stats, spin_s,
                                         drop_rate, drop_seed, spin_adaptive)
        self.address = self.endpoint.address
        #: The sockets served until the autopilot connects: the UDP port and its unix socket.
        self.endpoints = [self.endpoint]
        if unix:
            try:
                self.endpoints.append(DatagramEndpoint(self.address[1], self.stats, spin_s, drop_rate, drop_seed,
                                                       spin_adaptive, self.endpoint.core_watch, kind="unix"))
            except LinkError:
                self.endpoint.close()
                raise
        self.peer: tuple[str, int] | bytes | None = None  # (host, port) on udp, an abstract name on unix
        #: Set when the autopilot announced the end of the run: its STATUSTEXT, or "".
        self.peer_finished: str | None = None
        self._peer_text = ""
        #: Faults the autopilot forwarded (MAV_CMD_INJECT_FAILURE) with the last answer: :meth:`take_fault_requests`.
        self.fault_requests: list = []
        #: An :class:`~firmware_py.interface.placement.AdaptivePlacement` told of every frame, or None.
        self.placement = None

    def wait_for_autopilot(self) -> tuple[str, int] | bytes:
        """Wait for the autopilot's HEARTBEAT and lock onto its address.

        Raises
        ------
        LinkTimeout
            If no heartbeat arrives within ``start_timeout_s``.
        """
        where = " or ".join(describe_address(e.address) for e in self.endpoints)
        log.info("waiting for the autopilot on %s (system id %d)", where, self.system)
        deadline = time.perf_counter() + self.start_timeout_s
        sockets = {e.sock: e for e in self.endpoints}
        while True:
            try:
                ready = select.select(list(sockets), [], [], max(0.0, deadline - time.perf_counter()))[0]
            except InterruptedError:
                ready = []
            for sock in ready:
                endpoint = sockets[sock]
                got = endpoint.receive(0.0)
                if got is None:
                    continue
                data, address = got
                for msg_id, values in self.parser.parse(data):
                    if msg_id == ID_HEARTBEAT and heartbeat_status(values) not in (
                            mavlink2.MAV_STATE_POWEROFF, mavlink2.MAV_STATE_FLIGHT_TERMINATION):
                        self.peer = address
                        self.endpoint = endpoint
                        log.info("autopilot connected from %s", describe_address(address))
                        return address
            if time.perf_counter() >= deadline:
                raise LinkTimeout(f"no autopilot heartbeat on {where} within {self.start_timeout_s:g} s: "
                                  f"is mmc-autopilot running with -i {self.instance}?")

    def exchange(self, messages: Sequence[tuple[int, tuple]], time_usec: int,
                 while_waiting: Callable[[], None] | None = None) -> tuple:
        """Send one frame datagram and return the wire values of the HIL_ACTUATOR_CONTROLS answering it.

        Re-sends the same datagram every ``resend_s`` until the answer with this
        ``time_usec`` arrives; older answers (to re-sends) are counted and ignored.
        ``while_waiting``, if given, is called once right after the first send (work that
        can overlap the autopilot's step).

        Raises
        ------
        LinkTimeout
            If no answer arrives within ``timeout_s``.
        PeerAborted
            If the autopilot announces it is stopping.
        """
        if self.peer is None:
            raise LinkError("exchange before the autopilot connected")
        if self.placement is not None:
            self.placement.frame(time_usec)
        data = self.packer.pack(messages)
        peer = self.peer
        endpoint = self.endpoint
        stats = self.stats
        clock = time.perf_counter
        endpoint.send(data, peer)
        start = clock()
        if while_waiting is not None:
            while_waiting()
        deadline = start + self.timeout_s
        next_resend = start + self.resend_s
        while True:
            got = endpoint.receive(max(0.0, min(next_resend, deadline) - clock()))
            if got is not None:
                answer = self._handle(got, time_usec)
                if answer is not None:
                    return answer
            now = clock()
            if now >= deadline:
                got = endpoint.receive(0.0)
                if got is not None and (answer := self._handle(got, time_usec)) is not None:
                    return answer
                raise LinkTimeout(
                    f"autopilot at {describe_address(peer)} stopped answering: no HIL_ACTUATOR_CONTROLS for the frame "
                    f"of t = {time_usec * 1e-6:.3f} s (time_usec {time_usec}) within {self.timeout_s:g} s wall clock "
                    f"({stats.resent} re-sends so far)")
            if now >= next_resend:
                endpoint.send(data, peer)
                stats.resent += 1
                next_resend = now + self.resend_s

    def _handle(self, got, time_usec: int):
        data, address = got
        msgs = self.parser.parse(data)
        if not msgs:
            return None
        if address != self.peer:
            self.stats.foreign_source += 1
            return None
        answer = None
        commands = []
        for msg_id, values in msgs:
            if msg_id == ID_HIL_ACTUATOR_CONTROLS:
                t = values[0]
                if t == time_usec:
                    if answer is None:
                        answer = values
                    else:
                        self.stats.duplicates += 1
                elif t < time_usec:
                    self.stats.stale += 1
                else:
                    self.stats.unexpected_message += 1
            elif msg_id == ID_STATUSTEXT:
                self._peer_text = statustext_text(values)
            elif msg_id == ID_COMMAND_LONG:
                commands.append(values)
            elif msg_id == ID_HEARTBEAT:
                status = heartbeat_status(values)
                if status == mavlink2.MAV_STATE_POWEROFF:
                    self.peer_finished = self._peer_text
                elif status == mavlink2.MAV_STATE_FLIGHT_TERMINATION:
                    raise PeerAborted(f"autopilot aborted the run: {self._peer_text or 'no reason given'}")
        if commands and answer is not None:  # only with the answer accepted: a re-sent answer repeats them
            for values in commands:
                self._forwarded_command(values)
        if answer is None and self.peer_finished is not None:
            raise PeerAborted(f"autopilot ended the run outside the lockstep: {self.peer_finished or 'no reason'}")
        return answer

    def _forwarded_command(self, values: tuple) -> None:
        """A COMMAND_LONG of the answer: only MAV_CMD_INJECT_FAILURE is forwarded (docs/protocol.md)."""
        if values[7] != mavlink2.MAV_CMD_INJECT_FAILURE:
            self.stats.unexpected_message += 1
            return
        try:
            self.fault_requests.append(fault_from_command(values[0], values[1], values[2]))
        except FaultError as exc:
            log.warning("forwarded failure injection ignored: %s", exc)

    def set_spin(self, spin_s: float) -> None:
        """:meth:`DatagramEndpoint.set_spin` of the socket in use (the autopilot's, once it connected)."""
        self.endpoint.set_spin(spin_s)

    def take_fault_requests(self) -> list:
        """The forwarded faults since the last call."""
        out, self.fault_requests = self.fault_requests, []
        return out

    def notify(self, finished: bool, text: str, repeats: int = 3) -> None:
        """Tell the autopilot the run ended (``finished``) or is aborted; sent a few times."""
        if self.peer is None:
            return
        data = self.packer.pack(notice_messages(VEHICLE_COMPONENT, finished, text))
        for _ in range(repeats):
            self.endpoint.send(data, self.peer)

    def close(self) -> None:
        """Close the sockets."""
        for endpoint in self.endpoints:
            endpoint.close()
