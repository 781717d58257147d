"""The mission protocol (MISSION_INT): upload, download and clear, as QGroundControl and MAVSDK run it.

Each step is resent until the vehicle answers (wall-clock retries); a NACK raises
:class:`~gcs.connection.errors.MissionTransferError` with its MAV_MISSION_RESULT and the
vehicle's STATUSTEXT reason.
"""

from __future__ import annotations

import logging
from typing import Any, Callable, Iterable, Sequence

from firmware_py.mavlink.dialect import mavlink
from firmware_py.mavlink.mission_items import MissionItem

from .errors import MissionTransferError, enum_name
from .session import Session

__all__ = ["Missions"]

log = logging.getLogger(__package__)


class Missions(Session):
    """The mission protocol of a session."""

    def _mission_reply(self, types: Iterable[str]) -> Callable[[Any], bool]:
        wanted = set(types)
        return lambda m: m.get_type() in wanted and self._from_target(m) and self._for_us(m)

    def upload_mission(self, items: Sequence[MissionItem], mission_type: int = mavlink.MAV_MISSION_TYPE_MISSION,
                       retry_s: float = 2.0, retries: int = 5) -> None:
        """Upload ``items`` (replacing the vehicle's mission) with the MISSION_INT protocol.

        Raises
        ------
        MissionTransferError
            On a NACK (with its MAV_MISSION_RESULT and the vehicle's reason) or a timeout.
        """
        items = list(items)
        for k, item in enumerate(items):
            if item.seq != k:
                raise MissionTransferError(f"item {k} has sequence number {item.seq}: items must be numbered 0..n-1")
        count = len(items)
        texts_before = len(self.state.texts)
        pending = [mavlink.MAVLink_mission_count_message(self.target_system, self.target_component, count,
                                                         mission_type)]
        requested: set[int] = set()

        def send(attempt: int) -> None:
            self.send(pending[0])

        def accept(m) -> bool:
            return getattr(m, "mission_type", 0) == mission_type

        match = self._mission_reply(("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"))
        with self._subscribe(match) as box:
            while True:
                reply = self._exchange(send, box, accept, "mission upload", retry_s, retries)
                if reply is None:
                    raise MissionTransferError(f"mission upload of {count} items: the vehicle stopped answering "
                                               f"({len(requested)} items requested)")
                if reply.get_type() == "MISSION_ACK":
                    if reply.type == mavlink.MAV_MISSION_ACCEPTED:
                        log.info("mission of %d items uploaded", count)
                        return
                    reason = self._reason(texts_before)
                    raise MissionTransferError(f"mission upload refused: "
                                               f"{enum_name('MAV_MISSION_RESULT', reply.type)}"
                                               f"{': ' + reason if reason else ''}", int(reply.type))
                seq = int(reply.seq)
                if not 0 <= seq < count:
                    raise MissionTransferError(f"mission upload: the vehicle asked for item {seq} of {count}")
                requested.add(seq)
                msg = items[seq].to_message(self.target_system, self.target_component, bool(items[seq].current))
                msg.mission_type = mission_type
                pending[0] = msg

    def download_mission(self, mission_type: int = mavlink.MAV_MISSION_TYPE_MISSION, retry_s: float = 2.0,
                         retries: int = 5) -> list[MissionItem]:
        """Download the vehicle's mission.

        Raises
        ------
        MissionTransferError
            On a NACK or a timeout.
        """
        def of_type(m) -> bool:
            return getattr(m, "mission_type", 0) == mission_type

        def send_list(attempt: int) -> None:
            self.send(mavlink.MAVLink_mission_request_list_message(self.target_system, self.target_component,
                                                                   mission_type))

        with self._subscribe(self._mission_reply(("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ACK"))) as box:
            reply = self._exchange(send_list, box, lambda m: m.get_type() != "MISSION_ITEM_INT" and of_type(m),
                                   "mission download", retry_s, retries)
            if reply is None:
                raise MissionTransferError("mission download: no MISSION_COUNT from the vehicle")
            if reply.get_type() == "MISSION_ACK":
                raise MissionTransferError(f"mission download refused: "
                                           f"{enum_name('MAV_MISSION_RESULT', reply.type)}", int(reply.type))
            count = int(reply.count)
            items = []
            for seq in range(count):
                def send_request(attempt: int, seq=seq) -> None:
                    self.send(mavlink.MAVLink_mission_request_int_message(self.target_system, self.target_component,
                                                                          seq, mission_type))

                def accept(m, seq=seq) -> bool:
                    return of_type(m) and (m.get_type() == "MISSION_ACK"
                                           or (m.get_type() == "MISSION_ITEM_INT" and m.seq == seq))

                item = self._exchange(send_request, box, accept, f"mission item {seq}", retry_s, retries)
                if item is None:
                    raise MissionTransferError(f"mission download: no item {seq} of {count}")
                if item.get_type() == "MISSION_ACK":
                    raise MissionTransferError(f"mission download aborted by the vehicle at item {seq}: "
                                               f"{enum_name('MAV_MISSION_RESULT', item.type)}", int(item.type))
                items.append(MissionItem.from_message(item))
        self.send(mavlink.MAVLink_mission_ack_message(self.target_system, self.target_component,
                                                      mavlink.MAV_MISSION_ACCEPTED, mission_type))
        return items

    def clear_mission(self, mission_type: int = mavlink.MAV_MISSION_TYPE_MISSION, retry_s: float = 2.0,
                      retries: int = 3) -> None:
        """MISSION_CLEAR_ALL.

        Raises
        ------
        MissionTransferError
            On a NACK or a timeout.
        """
        def send(attempt: int) -> None:
            self.send(mavlink.MAVLink_mission_clear_all_message(self.target_system, self.target_component,
                                                                mission_type))

        with self._subscribe(self._mission_reply(("MISSION_ACK",))) as box:
            reply = self._exchange(send, box, lambda m: getattr(m, "mission_type", 0) == mission_type,
                                   "mission clear", retry_s, retries)
        if reply is None:
            raise MissionTransferError("mission clear: no MISSION_ACK from the vehicle")
        if reply.type != mavlink.MAV_MISSION_ACCEPTED:
            raise MissionTransferError(f"mission clear refused: {enum_name('MAV_MISSION_RESULT', reply.type)}",
                                       int(reply.type))
