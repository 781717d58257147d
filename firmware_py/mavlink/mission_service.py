"""The MAVLink mission protocol: upload, download, clear, set-current, progress.

Only the INT variants are served: an upload is pulled item by item with
MISSION_REQUEST_INT (a legacy MISSION_ITEM answer is accepted and converted), a download
answers both MISSION_REQUEST_INT and the legacy MISSION_REQUEST with MISSION_ITEM_INT.
``mission_type`` is honoured everywhere: fence and rally lists are empty (the geofence is
the GF_* parameters), clearing them is accepted, uploading items to them is NACKed with
MAV_MISSION_UNSUPPORTED.

An upload is checked as a whole when its last item arrives (:func:`plan_mission`: items,
frames, ranges, geofence, feasibility) and only then replaces the mission; any failure is
NACKed with its MAV_MISSION_RESULT and the previous mission stays, on the vehicle and for
download. Duplicate items (a client's retries) are ignored; the final item repeated after
the ACK gets the ACK again. A silent partner is re-asked every second of wall clock and
the upload is cancelled (MAV_MISSION_OPERATION_CANCELLED) after five tries.

Progress: MISSION_CURRENT (stream and on change) and MISSION_ITEM_REACHED (when an item's
last leg ends).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from firmware_py.commander import Mode
from firmware_py.navigation.mission_plan import PlanContext, plan_mission
from firmware_py.navigation.trajectory import Land, TrajectoryPoint

from .dialect import mavlink
from .mission_items import MAX_ITEMS, MissionError, MissionItem

__all__ = ["MissionService"]

log = logging.getLogger(__name__)

_MISSION = mavlink.MAV_MISSION_TYPE_MISSION
_FENCE = mavlink.MAV_MISSION_TYPE_FENCE
_RALLY = mavlink.MAV_MISSION_TYPE_RALLY
_ALL = mavlink.MAV_MISSION_TYPE_ALL
RETRY_S = 1.0
RETRIES = 5


@dataclass
class _Upload:
    link: object
    addr: tuple
    sysid: int
    compid: int
    count: int
    items: list
    last_request_s: float
    tries: int = 1


class MissionService:
    """Mission storage and protocol of one vehicle.

    Parameters
    ----------
    service : GcsService
    """

    def __init__(self, service) -> None:
        self.service = service
        self.items: list[MissionItem] = []
        self.current = 0
        self.upload: _Upload | None = None
        self._done: tuple | None = None  # (sysid, compid, count) of the last finished upload, for a repeated last item
        self._done_result = mavlink.MAV_MISSION_ACCEPTED
        self._reported: set[int] = set()
        self._seen_leg: int | None = None
        self._reached_len = 0
        self._was_mission = False
        self._polled_key: tuple | None = None
        self._sent_current: tuple | None = None
        self.results: dict[int, int] = {}
        self.speed_override: float | None = None

    @property
    def commander(self):
        return self.service.autopilot.commander

    def context(self) -> PlanContext:
        """The planning context (origin, parameters, airframe, live home and speed)."""
        ap = self.service.autopilot
        return PlanContext(ap.home, ap.params, ap.airframe, lambda: self.commander.home_ned_m,
                           lambda: self.speed_override)

    # ------------------------------------------------------------------ helpers
    def _ack(self, link, addr, sysid, compid, result: int, mission_type: int) -> None:
        self.results[result] = self.results.get(result, 0) + 1
        link.send(mavlink.MAVLink_mission_ack_message(sysid, compid, result, mission_type), addr)

    def _request(self, up: _Upload, seq: int) -> None:
        up.link.send(mavlink.MAVLink_mission_request_int_message(up.sysid, up.compid, seq, _MISSION), up.addr)

    def _start_point(self) -> TrajectoryPoint:
        c = self.commander
        return TrajectoryPoint(c.point.position, yaw=c.point.yaw)

    # ------------------------------------------------------------------ upload
    def handle_count(self, link, addr, msg, now_wall_s: float) -> None:
        """MISSION_COUNT: start (or restart) an upload."""
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        mtype = getattr(msg, "mission_type", _MISSION)
        if mtype in (_FENCE, _RALLY):
            result = mavlink.MAV_MISSION_ACCEPTED if msg.count == 0 else mavlink.MAV_MISSION_UNSUPPORTED
            if msg.count:
                self.service.statustext(mavlink.MAV_SEVERITY_WARNING, "fence/rally items not supported: "
                                        "use the GF_* parameters", link=link, addr=addr)
            self._ack(link, addr, sysid, compid, result, mtype)
            return
        if mtype != _MISSION:
            self._ack(link, addr, sysid, compid, mavlink.MAV_MISSION_UNSUPPORTED, mtype)
            return
        up = self.upload
        if up is not None and (up.sysid, up.compid, up.addr) != (sysid, compid, addr):
            self.service.statustext(mavlink.MAV_SEVERITY_WARNING, "mission upload busy with another client",
                                    link=link, addr=addr)
            self._ack(link, addr, sysid, compid, mavlink.MAV_MISSION_DENIED, mtype)
            return
        if up is not None and up.count == msg.count and not up.items:
            self._request(up, 0)  # the client re-sent its count: ask again
            return
        self.upload = None
        if msg.count > MAX_ITEMS:
            self.service.statustext(mavlink.MAV_SEVERITY_WARNING, f"mission of {msg.count} items: at most "
                                    f"{MAX_ITEMS}", link=link, addr=addr)
            self._ack(link, addr, sysid, compid, mavlink.MAV_MISSION_NO_SPACE, mtype)
            return
        if self.commander.mode is Mode.MISSION:
            self.service.statustext(mavlink.MAV_SEVERITY_WARNING, "mission upload denied while the mission "
                                    "runs: hold first", link=link, addr=addr)
            self._ack(link, addr, sysid, compid, mavlink.MAV_MISSION_DENIED, mtype)
            return
        if msg.count == 0:
            self._install([], link, addr, sysid, compid)
            return
        self.upload = _Upload(link, addr, sysid, compid, msg.count, [], now_wall_s)
        self._done = None
        self._request(self.upload, 0)

    def handle_item(self, link, addr, msg, now_wall_s: float) -> None:
        """MISSION_ITEM_INT (or legacy MISSION_ITEM) during an upload."""
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        up = self.upload
        if up is None or (up.sysid, up.compid, up.addr) != (sysid, compid, addr):
            if self._done == (sysid, compid, msg.seq + 1):
                self._ack(link, addr, sysid, compid, self._done_result, _MISSION)  # our ACK was lost
            else:
                link.counters.reject("mission item outside an upload")
            return
        if getattr(msg, "mission_type", _MISSION) != _MISSION:
            self._abort(mavlink.MAV_MISSION_ERROR, f"item {msg.seq} has mission_type {msg.mission_type}")
            return
        expected = len(up.items)
        if msg.seq < expected:
            return  # a duplicate; the request for `expected` is already out
        if msg.seq > expected:
            self._abort(mavlink.MAV_MISSION_INVALID_SEQUENCE, f"item {msg.seq} received, {expected} expected")
            return
        up.items.append(MissionItem.from_message(msg))
        up.last_request_s = now_wall_s
        up.tries = 1
        if len(up.items) < up.count:
            self._request(up, len(up.items))
            return
        self.upload = None
        self._install(up.items, up.link, up.addr, up.sysid, up.compid)

    def _abort(self, result: int, text: str) -> None:
        up = self.upload
        self.upload = None
        self.service.statustext(mavlink.MAV_SEVERITY_WARNING, f"mission upload failed: {text}", link=up.link,
                                addr=up.addr)
        self._ack(up.link, up.addr, up.sysid, up.compid, result, _MISSION)

    def _install(self, items: list, link, addr, sysid, compid) -> None:
        result = mavlink.MAV_MISSION_ACCEPTED
        try:
            legs = plan_mission(items, self.context(), self._start_point())
        except MissionError as exc:
            result = exc.result
            text = f"mission rejected: {exc}"
        else:
            outcome = self.commander.set_mission(legs)
            if outcome:
                self.items = list(items)
                self.current = 0
                self._reported.clear()
                text = f"mission accepted: {len(items)} items, {len(legs)} legs"
            else:
                result, text = mavlink.MAV_MISSION_DENIED, f"mission rejected: {outcome.reason}"
        log.info("%s", text)
        self.service.statustext(mavlink.MAV_SEVERITY_INFO if result == mavlink.MAV_MISSION_ACCEPTED
                                else mavlink.MAV_SEVERITY_WARNING, text[:200])
        self._done = (sysid, compid, len(items))
        self._done_result = result
        self._ack(link, addr, sysid, compid, result, _MISSION)
        self.send_current(force=True)

    def handle_ack(self, link, addr, msg) -> None:
        """MISSION_ACK from a client: a cancelled upload ends here."""
        up = self.upload
        if up is not None and (up.sysid, up.compid, up.addr) == (msg.get_srcSystem(), msg.get_srcComponent(), addr):
            if msg.type != mavlink.MAV_MISSION_ACCEPTED:
                log.info("mission upload cancelled by the client (%d)", msg.type)
                self.upload = None

    # ------------------------------------------------------------------ download, clear, current
    def handle_request_list(self, link, addr, msg) -> None:
        """MISSION_REQUEST_LIST: the count of the requested list."""
        mtype = getattr(msg, "mission_type", _MISSION)
        count = len(self.items) if mtype == _MISSION else 0
        if mtype not in (_MISSION, _FENCE, _RALLY):
            self._ack(link, addr, msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_UNSUPPORTED, mtype)
            return
        link.send(mavlink.MAVLink_mission_count_message(msg.get_srcSystem(), msg.get_srcComponent(), count, mtype),
                  addr)

    def handle_request(self, link, addr, msg) -> None:
        """MISSION_REQUEST_INT or legacy MISSION_REQUEST: one item, always as MISSION_ITEM_INT."""
        mtype = getattr(msg, "mission_type", _MISSION)
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        items = self.items if mtype == _MISSION else []
        if not 0 <= msg.seq < len(items):
            self._ack(link, addr, sysid, compid, mavlink.MAV_MISSION_INVALID_SEQUENCE, mtype)
            return
        link.send(items[msg.seq].to_message(sysid, compid, msg.seq == self.current_seq()), addr)

    def handle_clear_all(self, link, addr, msg) -> None:
        """MISSION_CLEAR_ALL of one list (or all)."""
        mtype = getattr(msg, "mission_type", _MISSION)
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        if mtype in (_FENCE, _RALLY):
            self._ack(link, addr, sysid, compid, mavlink.MAV_MISSION_ACCEPTED, mtype)
            return
        if mtype not in (_MISSION, _ALL):
            self._ack(link, addr, sysid, compid, mavlink.MAV_MISSION_UNSUPPORTED, mtype)
            return
        outcome = self.commander.set_mission([])
        if not outcome:
            self.service.statustext(mavlink.MAV_SEVERITY_WARNING, outcome.reason, link=link, addr=addr)
            self._ack(link, addr, sysid, compid, mavlink.MAV_MISSION_DENIED, mtype)
            return
        self.items = []
        self.current = 0
        self._ack(link, addr, sysid, compid, mavlink.MAV_MISSION_ACCEPTED, mtype)
        self.send_current(force=True)

    def leg_of(self, seq: int) -> int | None:
        """The first mission leg at or after item ``seq`` (None if there is none)."""
        for i, leg in enumerate(self.commander.mission):
            if leg.index >= seq:
                return i
        return None

    def set_current(self, seq: int) -> bool:
        """Make ``seq`` the current item; a running mission continues from there."""
        if not 0 <= seq < len(self.items) or self.leg_of(seq) is None:
            return False
        self.current = seq
        if self.commander.mode is Mode.MISSION:
            self.commander.start_mission(self.leg_of(seq))
        self._reported = {i for i in self._reported if i < seq}
        self.send_current(force=True)
        return True

    def handle_set_current(self, link, addr, msg) -> None:
        """MISSION_SET_CURRENT (answered with MISSION_CURRENT)."""
        if not self.set_current(msg.seq):
            self.service.statustext(mavlink.MAV_SEVERITY_WARNING, f"no mission item {msg.seq} to make current",
                                    link=link, addr=addr)
            self.send_current(force=True)

    def start(self, first_item: int | None = None):
        """Start (or resume from the current item) the mission; returns the commander's Result."""
        seq = self.current if first_item is None else first_item
        leg = self.leg_of(seq) if self.items else None
        if leg is None:
            leg = 0
        result = self.commander.start_mission(leg)
        if result:
            self.current = seq
            self._reported = {i for i in self._reported if i < seq}
            self.send_current(force=True)
        return result

    # ------------------------------------------------------------------ progress
    def current_seq(self) -> int:
        """The item being flown, or the one a start would fly."""
        c = self.commander
        if c.mode is Mode.MISSION and c.mission and 0 <= c.mission_leg < len(c.mission):
            return c.mission[c.mission_leg].index
        return self.current

    def mission_state(self) -> int:
        """MISSION_STATE of MISSION_CURRENT."""
        if not self.items:
            return mavlink.MISSION_STATE_NO_MISSION
        if self.commander.mode is Mode.MISSION:
            return mavlink.MISSION_STATE_ACTIVE
        nav = {leg.index for leg in self.commander.mission}
        if nav and nav <= self._reported:
            return mavlink.MISSION_STATE_COMPLETE
        return mavlink.MISSION_STATE_PAUSED if self._reported else mavlink.MISSION_STATE_NOT_STARTED

    def current_message(self):
        """MISSION_CURRENT now."""
        return mavlink.MAVLink_mission_current_message(self.current_seq(), len(self.items), self.mission_state(),
                                                       int(self.commander.mode is Mode.MISSION))

    def send_current(self, force: bool = False) -> None:
        """Send MISSION_CURRENT on every link if it changed (or ``force``)."""
        c = self.commander
        key = (c.mode, c.mission_leg, self.current, len(self.items), len(self._reported))
        if force or key != self._sent_current:
            self._sent_current = key
            self.service.broadcast(self.current_message())

    def _reached(self, index: int) -> None:
        if index not in self._reported:
            self._reported.add(index)
            self.service.broadcast(mavlink.MAVLink_mission_item_reached_message(index))

    def completed(self) -> None:
        """The mission's last leg ended: report its item reached."""
        c = self.commander
        if c.mission:
            self._reached(c.mission[-1].index)

    def _progress_key(self) -> tuple:
        """What the reports of :meth:`poll` depend on, besides an upload in progress."""
        c = self.commander
        return (c.mode, c.mission_leg, len(c.reached), id(c.mission), id(c.reached), self.current, len(self.items),
                len(self._reported))

    def poll(self, now_wall_s: float) -> None:
        """Upload retries and timeouts; MISSION_ITEM_REACHED and MISSION_CURRENT on change."""
        up = self.upload
        if up is None and self._progress_key() == self._polled_key:
            return  # nothing changed since the last poll (most frames)
        if up is not None and now_wall_s - up.last_request_s > RETRY_S:
            if up.tries >= RETRIES:
                self._abort(mavlink.MAV_MISSION_OPERATION_CANCELLED, "the client stopped sending items")
            else:
                up.tries += 1
                up.last_request_s = now_wall_s
                self._request(up, len(up.items))
        c = self.commander
        in_mission = c.mode is Mode.MISSION
        if in_mission and not self._was_mission:
            self._seen_leg = c.mission_leg
            self._reached_len = len(c.reached)
        if in_mission and self._seen_leg is not None and c.mission_leg != self._seen_leg:
            if c.mission_leg > self._seen_leg:
                nxt = c.mission[c.mission_leg].index
                for leg in c.mission[self._seen_leg:c.mission_leg]:
                    if leg.index != nxt:
                        self._reached(leg.index)
            self._seen_leg = c.mission_leg
        if len(c.reached) > self._reached_len:
            for index in c.reached[self._reached_len:]:
                last_legs = [leg for leg in c.mission if leg.index == index]
                if not in_mission or not last_legs or c.mission[c.mission_leg].index != index:
                    self._reached(index)
            self._reached_len = len(c.reached)
        elif len(c.reached) < self._reached_len:
            self._reached_len = len(c.reached)
        if self._was_mission and not in_mission:
            if c.mode is Mode.DISARMED and c.landed and isinstance(c.reference, Land) and c.mission:
                self._reached(c.mission[min(c.mission_leg, len(c.mission) - 1)].index)  # landed and disarmed
            self.current = self.current_seq_after_stop()
        self._was_mission = in_mission
        self.send_current()
        self._polled_key = self._progress_key()

    def current_seq_after_stop(self) -> int:
        """Where a resumed mission would continue: the leg the commander stopped in."""
        c = self.commander
        if c.mission and 0 <= c.mission_leg < len(c.mission):
            return c.mission[c.mission_leg].index
        return self.current
