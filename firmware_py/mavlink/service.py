"""The ground-station service of the autopilot: every MAVLink link and protocol, one poll.

:class:`GcsService` owns the UDP links and serves telemetry, commands, parameters,
missions, offboard set-points and signing for one :class:`~firmware_py.autopilot.Autopilot`.
It is driven entirely by :meth:`GcsService.poll`, which the autopilot's main loop calls
once per step (in-process or two-process), right after ``autopilot.step(frame)``::

    service = GcsService(autopilot)              # default links, instance 0
    while running:
        command = autopilot.step(frame)
        service.poll(time.monotonic(), frame)   # non-blocking
    service.close()

``poll`` never blocks: it reads what the sockets hold (within a budget, at most every
:data:`RX_PERIOD_S` of wall clock), answers, runs the
failsafe checks that belong to the link (ground-station heartbeat loss, measured in wall
clock; battery) and sends what is due. All state changes go through the commander's
requests, in the thread that steps the autopilot, so no locking is needed.
"""

from __future__ import annotations

import logging
import math
import select
import time
from typing import Callable, Sequence

from firmware_py.battery import BatteryMonitor
from firmware_py.interface.ids import API_LOCAL_PORT, API_PORT, GCS_LOCAL_PORT, GCS_PORT

from .commands import CommandService
from .dialect import mavlink
from .link import LinkConfig, UdpLink
from .mission_service import MissionService
from .modes import decode_custom_mode
from .offboard import OffboardInput, SetpointError
from .param_service import ParamService
from .signing import Signing
from .telemetry import Telemetry

__all__ = ["BUNDLE_PERIOD_US", "RX_PERIOD_S", "GcsService", "default_links", "GCS_PORT", "API_PORT"]

log = logging.getLogger(__name__)


_SEVERITY = {"info": mavlink.MAV_SEVERITY_INFO, "warning": mavlink.MAV_SEVERITY_WARNING,
             "critical": mavlink.MAV_SEVERITY_CRITICAL}
_STATUSTEXT_LEN = 50
#: The streams and the forwarded truth leave in bundles, at most every this much vehicle time
#: and of wall clock: on the 50 ms grid of the fastest default streams (20 Hz), which leave at
#: once; the rest waits at most that long. Announcements (STATUSTEXT, mission progress,
#: HEARTBEAT, parameter values) leave at the end of their poll with what was held, replies to one
#: peer at once (docs/gcs.md, "Telemetry").
BUNDLE_PERIOD_US = 50_000
#: The links are read at most this often (wall clock, s): at ``--speedup 0`` a poll comes every
#: 0.1-0.2 ms, and a system call for sockets that mostly hold nothing cost as much as the rest of it.
RX_PERIOD_S = 0.0005
_FTP_ACK, _FTP_NAK, _FTP_ERR_UNKNOWN_COMMAND = 128, 129, 7


def default_links(instance: int = 0, host: str = "127.0.0.1", gcs_port: int = GCS_PORT, api_port: int = API_PORT,
                  gcs_local_port: int = GCS_LOCAL_PORT, api_local_port: int = API_LOCAL_PORT,
                  gcs_signing: Signing | None = None) -> list[LinkConfig]:
    """The two standard links of vehicle ``instance`` (PX4's port plan).

    Parameters
    ----------
    instance : int
        Adds ``instance`` to the API remote port and to both local ports (a local port of
        0 stays 0: any free port).
    host : str
        Where the ground station and API clients run (and where the links bind).
    gcs_port, api_port : int
        Remote ports sent to first (QGroundControl 14550, MAVSDK 14540).
    gcs_local_port, api_local_port : int
        Local ports.
    gcs_signing : Signing, optional
        Signing of the GCS link (the API link never signs: MAVSDK cannot).
    """
    def offset(port: int) -> int:
        return port + instance if port else 0

    return [
        LinkConfig("gcs", (host, offset(gcs_local_port)), (host, gcs_port), signing=gcs_signing),
        LinkConfig("api", (host, offset(api_local_port)), (host, offset(api_port))),
    ]


class GcsService:
    """MAVLink endpoint of one autopilot.

    Parameters
    ----------
    autopilot : Autopilot
        The flight software served (its ``commander``, ``params``, ``estimate``,
        ``reference``, ``command``, ``airframe`` and ``home``).
    links : sequence of LinkConfig, optional
        Default: :func:`default_links` of ``instance``.
    instance : int
        Vehicle instance: system id ``1 + instance`` and the port offsets.
    system_id : int, optional
        Overrides ``1 + instance``.
    unix_clock : callable
        Unix time in seconds (signing timestamps, SYSTEM_TIME).
    max_datagrams_per_poll : int
        Read budget per link and poll.
    allow_unsigned_remote : bool
        Permit an unsigned link on a non-loopback address next to a signed one (refused by
        default: it would bypass the signing).
    bundle_period_us : int
        Broadcast frames are held and sent together at most this often, in vehicle time and
        in wall-clock time (:data:`BUNDLE_PERIOD_US`; 0 sends them with every poll).

    Attributes
    ----------
    counters : dict
        Messages ignored by the service, by reason (wrong target, unhandled, ...).
    """

    def __init__(self, autopilot, links: Sequence[LinkConfig] | None = None, *, instance: int = 0,
                 system_id: int | None = None, unix_clock: Callable[[], float] = time.time,
                 max_datagrams_per_poll: int = 64, allow_unsigned_remote: bool = False,
                 bundle_period_us: int = BUNDLE_PERIOD_US) -> None:
        configs = list(links) if links is not None else default_links(instance)
        if any(c.signing is not None for c in configs) and not allow_unsigned_remote:
            for c in configs:
                if c.signing is None and not c.loopback:
                    raise ValueError(f"link {c.name} is unsigned and bound to {c.local[0]}: bind it to loopback "
                                     "or pass allow_unsigned_remote=True")
        self.autopilot = autopilot
        self.system_id = int(system_id if system_id is not None else 1 + instance)
        if not 1 <= self.system_id <= 254:
            raise ValueError(f"system id {self.system_id} outside [1, 254]")
        self.component_id = mavlink.MAV_COMP_ID_AUTOPILOT1
        self.unix_clock = unix_clock
        self.max_datagrams_per_poll = int(max_datagrams_per_poll)
        self.links: list[UdpLink] = []
        try:
            for config in configs:
                self.links.append(UdpLink(config, self.system_id, self.component_id))
        except OSError:
            self.close()
            raise
        self._battery_monitor = BatteryMonitor(autopilot)
        self.battery = self._battery_monitor.battery
        self.telemetry = Telemetry(self)
        for link in self.links:
            self.telemetry.add_link(link)
        self.params = ParamService(self, autopilot.params)
        self.missions = MissionService(self)
        self.commands = CommandService(self)
        self.offboard = OffboardInput()
        self.counters: dict[str, int] = {}
        self.vehicle_time_us = 0
        self.last_gps = None
        self._last_pose_us: int | None = None
        self._frames = 0
        self._gcs_heard_s: float | None = None
        self.link_lost = False
        self._next_heartbeat_s = -math.inf
        self._next_heartbeat_us = 0
        self._heartbeat_key = None
        self._next_expiry_s = -math.inf
        self._home = None
        self._baro_fault = False  # the estimator's barometer fault, as last announced
        self._queued: list[tuple[int, tuple, Sequence[UdpLink]]] = []
        self._readable = select.poll()
        self._link_of_fd = {}
        for link in self.links:
            self._readable.register(link.fileno(), select.POLLIN)
            self._link_of_fd[link.fileno()] = link
        if not (isinstance(bundle_period_us, int) and 0 <= bundle_period_us <= 1_000_000):
            raise ValueError(f"bundle period {bundle_period_us!r} us outside [0, 1000000]")
        self._bundle_us = bundle_period_us
        self._bundle_s = bundle_period_us * 1e-6
        self._next_flush_us = 0
        self._next_flush_s = -math.inf
        self._next_rx_s = -math.inf
        self._soon = False  # something not to hold was sent: flush at the end of the poll
        self._holding = False  # the links hold the broadcast frames for a bundle
        self._signing_links = [link for link in self.links if link.signing is not None]
        self._estimator = getattr(autopilot, "estimator", None)
        self._closed = False
        self._dispatch = {
            "HEARTBEAT": self._on_heartbeat,
            "PING": self._on_ping,
            "TIMESYNC": self._on_timesync,
            "COMMAND_LONG": self._on_command,
            "COMMAND_INT": self._on_command,
            "PARAM_REQUEST_LIST": lambda l, a, m: self.params.handle_request_list(l, a, m),
            "PARAM_REQUEST_READ": lambda l, a, m: self.params.handle_request_read(l, a, m),
            "PARAM_SET": lambda l, a, m: self.params.handle_set(l, a, m),
            "MISSION_COUNT": lambda l, a, m: self.missions.handle_count(l, a, m, self._now),
            "MISSION_ITEM_INT": lambda l, a, m: self.missions.handle_item(l, a, m, self._now),
            "MISSION_ITEM": lambda l, a, m: self.missions.handle_item(l, a, m, self._now),
            "MISSION_REQUEST_LIST": lambda l, a, m: self.missions.handle_request_list(l, a, m),
            "MISSION_REQUEST_INT": lambda l, a, m: self.missions.handle_request(l, a, m),
            "MISSION_REQUEST": lambda l, a, m: self.missions.handle_request(l, a, m),
            "MISSION_ACK": lambda l, a, m: self.missions.handle_ack(l, a, m),
            "MISSION_CLEAR_ALL": lambda l, a, m: self.missions.handle_clear_all(l, a, m),
            "MISSION_SET_CURRENT": lambda l, a, m: self.missions.handle_set_current(l, a, m),
            "SET_POSITION_TARGET_LOCAL_NED": self._on_setpoint,
            "SET_MODE": self._on_set_mode,
            "SETUP_SIGNING": self._on_setup_signing,
            "FILE_TRANSFER_PROTOCOL": self._on_ftp,
        }
        self._now = 0.0
        self._text_id = 0

    # ------------------------------------------------------------------ lifecycle
    def flush(self) -> None:
        """Send the broadcast frames held for the next bundle now."""
        self._holding = False
        if not self._closed:
            for link in self.links:
                link.flush_bundle()

    def close(self) -> None:
        """Send what is held, close every socket (idempotent)."""
        self.flush()
        self._closed = True
        for link in self.links:
            link.close()

    def __enter__(self) -> "GcsService":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def on_reboot(self):
        """Called with ``"reboot"`` or ``"shutdown"`` after a PREFLIGHT_REBOOT_SHUTDOWN is accepted
        (None: the command is answered UNSUPPORTED)."""
        return self.commands.on_reboot

    @on_reboot.setter
    def on_reboot(self, callback) -> None:
        self.commands.on_reboot = callback

    def link(self, name: str) -> UdpLink:
        """The link called ``name``."""
        for link in self.links:
            if link.name == name:
                return link
        raise KeyError(name)

    def _count(self, reason: str) -> None:
        self.counters[reason] = self.counters.get(reason, 0) + 1

    # ------------------------------------------------------------------ the poll
    def poll(self, now_wall_s: float, frame=None) -> None:
        """Serve the links once; call after every ``autopilot.step(frame)``.

        Parameters
        ----------
        now_wall_s : float
            A monotonic wall clock in seconds (``time.monotonic()``): link-loss and
            protocol retries are timed by it.
        frame : SensorFrame, optional
            The frame just stepped: gives GPS_RAW_INT its fix and SYS_STATUS which
            position sensors exist. Without frames, a converged estimate is reported as GPS.
        """
        if self._closed:
            return
        self._now = now_wall_s
        ap = self.autopilot
        if frame is not None:
            self._frames += 1
            if frame.gps is not None:
                self.last_gps = frame.gps
            if frame.pose is not None:
                self._last_pose_us = frame.time_us
        est = ap.estimate
        if est is not None:
            self.vehicle_time_us = est.time_us
        elif frame is not None:
            self.vehicle_time_us = frame.time_us
        links = self.links
        for link in self._signing_links:
            if link.signing.key is not None:
                link.signing.tick(self.unix_clock())
        if not self._holding:
            self._holding = True
            for link in links:
                link.begin_bundle()
        try:
            # The queued messages first: the forwarded ground truth is a frame older than the streams
            # (it travels with the next frame), and a recorder's sample-and-hold table takes each
            # value at the vehicle time it has reached when the value arrives.
            if self._queued:
                queued, self._queued = self._queued, []
                for msg_id, values, to in queued:
                    for link in to:
                        link.send_wire(msg_id, values)
            if now_wall_s >= self._next_rx_s:  # at most every RX_PERIOD_S of wall clock: mostly nothing there
                self._next_rx_s = now_wall_s + RX_PERIOD_S
                for fd, events in self._readable.poll(0):  # one system call for every link
                    link = self._link_of_fd[fd]
                    for msg, addr, _ in link.receive(now_wall_s, self.max_datagrams_per_poll, ready=events):
                        self._handle(link, addr, msg)
            self._vehicle_checks(now_wall_s)
            self.params.poll()
            self.missions.poll(now_wall_s)
            self._heartbeat(now_wall_s)
            self.telemetry.poll(self.vehicle_time_us if est is not None else None)
        finally:
            t_us = self.vehicle_time_us
            if self._soon or t_us >= self._next_flush_us or now_wall_s >= self._next_flush_s or \
                    t_us < self._next_flush_us - self._bundle_us:  # due, or the vehicle restarted
                self._soon = self._holding = False
                period = self._bundle_us
                self._next_flush_us = t_us - t_us % period + period if period else t_us
                self._next_flush_s = now_wall_s + self._bundle_s
                for link in links:
                    link.flush_bundle()
        if now_wall_s >= self._next_expiry_s:
            self._next_expiry_s = now_wall_s + 1.0
            for link in self.links:
                link.expire_peers(now_wall_s)

    def __call__(self, software, frame, command) -> None:
        """Link-service hook of :class:`firmware_py.hil_link.FlightSoftware`: poll now."""
        self.poll(time.monotonic(), frame)

    def _handle(self, link: UdpLink, addr, msg) -> None:
        failures = getattr(self.autopilot, "failures", None)
        if failures is not None and failures.active and failures.is_active("mavlink_signal") and not (
                msg.get_type() == "COMMAND_LONG" and msg.command == mavlink.MAV_CMD_INJECT_FAILURE):
            self._count("injected link failure")  # the injected signal loss: only its clearing gets through
            return
        if msg.get_srcSystem() == self.system_id and msg.get_srcComponent() == self.component_id:
            self._count("own system id")
            link.counters.reject("own system id")
            return
        target = getattr(msg, "target_system", None)
        if target is not None and target not in (0, self.system_id):
            self._count("wrong target system")
            link.counters.reject("wrong target")
            return
        comp = getattr(msg, "target_component", None)
        if comp is not None and comp not in (0, self.component_id) and msg.get_type() != "PING":
            self._count("wrong target component")
            link.counters.reject("wrong target")
            return
        handler = self._dispatch.get(msg.get_type())
        if handler is None:
            self._count("unhandled")
            return
        try:
            handler(link, addr, msg)
        except Exception:  # one bad message must not stop the service
            self._count("handler error")
            log.exception("error handling %s from %s", msg.get_type(), addr)

    # ------------------------------------------------------------------ sending
    def broadcast(self, msg) -> None:
        """Send ``msg`` on every link to every destination, at the end of the poll (not held for the bundle)."""
        self._soon = True
        for link in self.links:
            link.send(msg)

    def send_soon(self) -> None:
        """What was sent is not to be held for the bundle: send it at the end of the poll."""
        self._soon = True

    def broadcast_wire(self, msg_id: int, values: tuple) -> None:
        """:meth:`broadcast` of a message given as wire values (:meth:`UdpLink.send_wire`)."""
        for link in self.links:
            link.send_wire(msg_id, values)

    def queue_wire(self, msg_id: int, values: tuple, links: list | None = None) -> None:
        """Send a message (wire values) with the next :meth:`poll`, in its datagrams, on ``links``
        (default: broadcast on every link)."""
        if not self._closed:
            self._queued.append((msg_id, values, self.links if links is None else links))

    def statustext(self, severity: int, text: str, link: UdpLink | None = None, addr=None) -> None:
        """STATUSTEXT (chunked above 50 characters) to one peer, or to everyone."""
        data = text.encode("ascii", errors="replace")
        chunks = [data[i:i + _STATUSTEXT_LEN] for i in range(0, len(data), _STATUSTEXT_LEN)] or [b""]
        if len(chunks) > 1 and len(chunks[-1]) == _STATUSTEXT_LEN:
            chunks.append(b"")
        self._text_id = self._text_id % 65535 + 1
        text_id = self._text_id if len(chunks) > 1 else 0
        for i, chunk in enumerate(chunks):
            msg = mavlink.MAVLink_statustext_message(severity, chunk, text_id, i)
            if link is None:
                self.broadcast(msg)
            else:
                link.send(msg, addr)

    def home_changed(self) -> None:
        """Send HOME_POSITION now (home was set or moved)."""
        self._home = self.autopilot.commander.home_ned_m
        msg = self.telemetry.builders[mavlink.MAVLINK_MSG_ID_HOME_POSITION]()
        if msg is not None:
            self.broadcast(msg)

    # ------------------------------------------------------------------ vehicle state
    def active_failsafes(self) -> set:
        """Names of the commander's active failsafes (it has no public accessor yet)."""
        return set(getattr(self.autopilot.commander, "_failsafes", ()))

    def prearm_ok(self) -> bool:
        """The commander's pre-arm checks would pass (SYS_STATUS PREARM_CHECK health)."""
        est = self.autopilot.estimate
        c = self.autopilot.commander
        if c.armed:
            return True
        return est is not None and est.healthy and est.converged and c.landed

    def position_sources(self, healthy: bool = False) -> tuple[bool, bool]:
        """(GNSS, external pose) present, or with ``healthy`` recently received."""
        est = self.autopilot.estimate
        if self._frames == 0:
            ok = est is not None and (est.converged or not healthy)
            return ok, False
        now = self.vehicle_time_us
        gps = self.last_gps is not None
        pose = self._last_pose_us is not None
        if healthy:
            gps = gps and self.last_gps.fix_type >= 3 and now - self.last_gps.time_us < 2_000_000
            pose = pose and now - self._last_pose_us < 1_000_000
        return gps, pose

    def system_status(self) -> int:
        """HEARTBEAT.system_status."""
        if self.commands.reboot_request == "shutdown":
            return mavlink.MAV_STATE_POWEROFF
        ap = self.autopilot
        est = ap.estimate
        if est is None:
            return mavlink.MAV_STATE_BOOT
        c = ap.commander
        if not c.armed:
            return mavlink.MAV_STATE_STANDBY
        if not est.healthy:
            return mavlink.MAV_STATE_EMERGENCY
        if self.active_failsafes():
            return mavlink.MAV_STATE_CRITICAL
        return mavlink.MAV_STATE_ACTIVE

    def outside_fence(self, target) -> str:
        """Why ``target`` (NED) is outside the geofence, or ``""``."""
        c = self.autopilot.commander
        home = c.home_ned_m or c.point.position
        p = self.autopilot.params
        radius, ceiling = float(p["GF_MAX_HOR_DIST"]), float(p["GF_MAX_VER_DIST"])
        if radius > 0.0 and math.hypot(target[0] - home[0], target[1] - home[1]) > radius:
            return f"outside the geofence radius {radius:g} m"
        if ceiling > 0.0 and home[2] - target[2] > ceiling:
            return f"above the geofence ceiling {ceiling:g} m"
        return ""

    def _vehicle_checks(self, now_wall_s: float) -> None:
        ap = self.autopilot
        c = ap.commander
        est = ap.estimate
        t_us = self.vehicle_time_us
        if est is not None and c.home_ned_m is None and est.converged and est.healthy and not c.armed:
            c.set_home(est.position_ned_m, manual=False)
        home = c.home_ned_m
        if home is not self._home and home != self._home:
            self.home_changed()
        estimator = self._estimator
        baro_fault = estimator is not None and bool(getattr(estimator, "baro_fault", False))
        if baro_fault != self._baro_fault:
            self._baro_fault = baro_fault
            source = estimator.height_reference
            if baro_fault:
                self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "barometer fault: " + (
                    f"height from {source}" if source != "baro" else "no other height source"))
            else:
                self.statustext(mavlink.MAV_SEVERITY_INFO, f"barometer recovered: height from {source}")
        if est is not None and t_us >= self._battery_monitor.next_us:
            self._battery_monitor.step(t_us, est.rotor_speed_rad_s, c.armed)
        if self._gcs_heard_s is not None:
            silent = now_wall_s - self._gcs_heard_s
            if not self.link_lost and silent > float(ap.params["COM_DL_LOSS_T"]):
                self.link_lost = True
                log.warning("no ground-station heartbeat for %.1f s (wall clock)", silent)
                c.report_link_lost()
        for event in c.pop_events() if c.events else ():
            if event.text == "mission complete":  # the commander's announcement: the last item is done
                self.missions.completed()
            self.statustext(_SEVERITY.get(event.severity, mavlink.MAV_SEVERITY_INFO), event.text)

    def _heartbeat(self, now_wall_s: float) -> None:
        c = self.autopilot.commander
        est = self.autopilot.estimate
        key = (c.mode, est is None or est.healthy, len(getattr(c, "_failsafes", ())), self.commands.reboot_request)
        t_us = self.vehicle_time_us
        if now_wall_s >= self._next_heartbeat_s or t_us >= self._next_heartbeat_us or key != self._heartbeat_key:
            self._next_heartbeat_s = now_wall_s + 1.0
            self._next_heartbeat_us = t_us + 1_000_000
            self._heartbeat_key = key
            self.broadcast(self.telemetry.heartbeat())

    # ------------------------------------------------------------------ message handlers
    def _on_heartbeat(self, link, addr, msg) -> None:
        if msg.type != mavlink.MAV_TYPE_GCS:
            return
        self._gcs_heard_s = self._now
        if self.link_lost:
            self.link_lost = False
            log.info("ground-station heartbeat back on link %s", link.name)
            self.autopilot.commander.clear_failsafe("link")

    def _on_ping(self, link, addr, msg) -> None:
        if msg.target_system == 0 and msg.target_component == 0:
            link.send(mavlink.MAVLink_ping_message(msg.time_usec, msg.seq, msg.get_srcSystem(),
                                                   msg.get_srcComponent()), addr)

    def _on_timesync(self, link, addr, msg) -> None:
        if msg.tc1 == 0:
            link.send(mavlink.MAVLink_timesync_message(int(self.vehicle_time_us * 1000), msg.ts1), addr)

    def _on_command(self, link, addr, msg) -> None:
        self.commands.handle(link, addr, msg, self._now)

    def _on_set_mode(self, link, addr, msg) -> None:
        if not msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self._count("SET_MODE without custom mode")
            return
        info = decode_custom_mode(float(msg.custom_mode))
        if info is None:
            self.statustext(mavlink.MAV_SEVERITY_WARNING, f"unknown mode 0x{msg.custom_mode:08x}", link=link,
                            addr=addr)
            return
        outcome = self.commands.mode_request(info)
        if not outcome:
            self.statustext(mavlink.MAV_SEVERITY_WARNING, outcome.reason, link=link, addr=addr)

    def _on_setpoint(self, link, addr, msg) -> None:
        ap = self.autopilot
        est = ap.estimate
        if est is None:
            self._count("set-point before the first estimate")
            return
        c = ap.commander
        try:
            point = self.offboard.convert(msg, self.vehicle_time_us * 1e-6, est, float(ap.params["COM_OF_LOSS_T"]))
        except SetpointError as exc:
            self._count("set-point refused")
            log.debug("set-point refused: %s", exc)
            return
        if not c.set_offboard_point(point):
            self._count("set-point refused")

    def _on_setup_signing(self, link, addr, msg) -> None:
        if link.signing is None:
            self._count("SETUP_SIGNING on an unsigned link")
            return
        link.signing.set_key(bytes(msg.secret_key), msg.initial_timestamp)
        state = "on" if link.signing.required else "off"
        log.info("signing %s on link %s (SETUP_SIGNING from %d/%d)", state, link.name, msg.get_srcSystem(),
                 msg.get_srcComponent())
        self.statustext(mavlink.MAV_SEVERITY_NOTICE, f"signing {state} on link {link.name}")

    def _on_ftp(self, link, addr, msg) -> None:
        # No MAVLink FTP here: NAK every request with ErrUnknownCommand, so clients that try it
        # anyway (MAVProxy's parameter download) fall back at once instead of timing out.
        req = bytes(msg.payload[:12])
        if len(req) < 12 or req[3] in (_FTP_ACK, _FTP_NAK):
            return
        seq = (req[0] | req[1] << 8) + 1
        reply = bytearray(251)
        reply[0:2] = (seq & 0xFFFF).to_bytes(2, "little")
        reply[2] = req[2]  # session
        reply[3] = _FTP_NAK
        reply[4] = 1  # size
        reply[5] = req[3]  # req_opcode
        reply[12] = _FTP_ERR_UNKNOWN_COMMAND
        link.send(mavlink.MAVLink_file_transfer_protocol_message(0, msg.get_srcSystem(), msg.get_srcComponent(),
                                                                 list(reply)), addr)

    # ------------------------------------------------------------------ diagnostics
    def stats(self) -> dict:
        """Counters of the service and of every link (for logs and tests)."""
        out = {"service": dict(self.counters), "params_rejected": self.params.rejected,
               "mission_results": dict(self.missions.results)}
        for link in self.links:
            c = link.counters
            entry = {k: v for k, v in vars(c).items() if k != "by_reason"}
            entry["by_reason"] = dict(c.by_reason)
            if link.signing is not None:
                entry["signing"] = dict(vars(link.signing.counters))
            out[link.name] = entry
        return out
