"""Helpers of the signing tests (no tests here): a strict keyed receiver and a signed ground station's mixed traffic.

:class:`StrictReceiver` takes a vehicle's frames as pymavlink (and so MAVProxy and
QGroundControl) does with a key and no unsigned callback: every frame must be signed with
the key and carry a timestamp above the previous one of its stream, else it is dropped.
It also checks that the sequence numbers run on without a gap (nothing lost or dropped on
a link whose only peer it is).

:class:`MixedTraffic` is a ground station keyed on the vehicle time it receives: parameter
sets with a command in the same datagram, parameter list bursts, pings, message-interval
changes, a mission upload and download, arm, take-off and land. Every request's answer is
checked in :meth:`MixedTraffic.missing`.
"""

from __future__ import annotations

import struct
import time

from firmware_py.interface.geodesy import ned_to_geodetic
from firmware_py.mavlink.dialect import mavlink as M
from firmware_py.mavlink.signing import signing_timestamp


class StrictReceiver:
    """Parses datagrams from one vehicle with ``key``; counts what a keyed client would drop."""

    def __init__(self, key: bytes, sysid: int) -> None:
        self.mav = M.MAVLink(None)
        self.mav.robust_parsing = True
        self.mav.signing.secret_key = key
        self.sysid = sysid
        self.frames = 0
        self.seq_gaps = 0
        self.not_increasing = 0
        self._last_stamp: dict = {}
        self._last_seq: int | None = None
        self.types: dict[str, int] = {}

    @property
    def dropped(self) -> int:
        """Frames pymavlink refused (unsigned, bad signature, old timestamp)."""
        s = self.mav.signing
        return s.badsig_count + s.reject_count + s.unsigned_count

    def feed(self, data: bytes) -> list:
        """The accepted messages of one datagram, in order."""
        out = []
        for msg in self.mav.parse_buffer(data) or []:
            if msg.get_msgId() < 0 or msg.get_srcSystem() != self.sysid:
                continue
            buf = bytes(msg.get_msgbuf())
            low, high = struct.unpack_from("<IH", buf, len(buf) - 12)
            stream = (buf[-13], buf[5], buf[6])
            stamp = low | high << 32
            if not msg.get_signed() or stamp <= self._last_stamp.get(stream, -1):
                self.not_increasing += 1
            self._last_stamp[stream] = stamp
            seq = msg.get_seq()
            if self._last_seq is not None and seq != (self._last_seq + 1) & 0xFF:
                self.seq_gaps += 1
            self._last_seq = seq
            self.frames += 1
            self.types[msg.get_type()] = self.types.get(msg.get_type(), 0) + 1
            out.append(msg)
        return out


class MixedTraffic:
    """A signed ground station's requests, keyed on the vehicle time it has seen.

    Parameters
    ----------
    key : bytes
    target : int
        The vehicle's system id.
    home : Home
        Where the vehicle's NED origin is (for the mission's waypoint).
    fly : bool
        Also arm, take off (at 8 s) and land (at 30 s).
    """

    def __init__(self, key: bytes, target: int, home, fly: bool = True) -> None:
        self.tx = M.MAVLink(None, srcSystem=245, srcComponent=190)
        s = self.tx.signing
        s.secret_key, s.sign_outgoing, s.link_id = key, True, 1
        s.timestamp = signing_timestamp(time.time())
        self.target = target
        self.fly = fly
        lat, lon, _ = ned_to_geodetic(home, 2.0, 0.0, 0.0)
        self.items = [(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 1.5), (M.MAV_CMD_NAV_WAYPOINT, int(lat * 1e7), int(lon * 1e7), 1.5),
                      (M.MAV_CMD_NAV_LAND, 0, 0, 0.0)]
        self.t_s = 0.0
        self._next = {"heartbeat": 0.0, "param_set": 1.0, "list": 2.0, "ping": 1.5}
        self.param_sets: list[float] = []
        self.echoes: set[float] = set()
        self.commands = 0
        self.acks = 0
        self.pings = 0
        self.pongs = 0
        self.param_count = 0
        self.lists = 0
        self.listed: list[set] = []
        self.upload = "idle"
        self.download: dict[int, object] = {}
        self.download_count: int | None = None
        self.armed = False
        self.took_off = self.landed = False
        self.interval_changes = 0
        self.truth_asked = False

    # ------------------------------------------------------------------ frames
    def _pack(self, msg) -> bytes:
        buf = msg.pack(self.tx)
        self.tx.seq = (self.tx.seq + 1) & 0xFF
        return buf

    def _command(self, command: int, *params: float) -> bytes:
        p = list(params) + [0.0] * (7 - len(params))
        self.commands += 1
        return self._pack(M.MAVLink_command_long_message(self.target, 1, command, 0, *p))

    def _item(self, seq: int) -> bytes:
        command, x, y, z = self.items[seq]
        return self._pack(M.MAVLink_mission_item_int_message(
            self.target, 1, seq, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command, 0, 1, 0, 0, 0, float("nan"), x, y, z,
            M.MAV_MISSION_TYPE_MISSION))

    # ------------------------------------------------------------------ the script
    def react(self, msgs) -> list[bytes]:
        """Datagrams to send after these received messages."""
        out: list[bytes] = []
        for m in msgs:
            kind = m.get_type()
            if hasattr(m, "time_boot_ms"):
                self.t_s = max(self.t_s, m.time_boot_ms * 1e-3)
            if kind == "PARAM_VALUE":
                self.param_count = m.param_count
                if m.param_id == "MIS_TAKEOFF_ALT":
                    self.echoes.add(round(m.param_value, 4))
                if self.listed:
                    self.listed[-1].add(m.param_index)
            elif kind == "COMMAND_ACK":
                self.acks += 1
            elif kind == "PING" and m.target_system == 245:
                self.pongs += 1
            elif kind == "HEARTBEAT":
                self.armed = bool(m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            elif kind == "MISSION_REQUEST_INT" and self.upload == "sent":
                out.append(self._item(m.seq))
            elif kind == "MISSION_ACK" and self.upload == "sent":
                self.upload = "accepted" if m.type == M.MAV_MISSION_ACCEPTED else f"refused {m.type}"
                out.append(self._pack(M.MAVLink_mission_request_list_message(self.target, 1, 0)))
            elif kind == "MISSION_COUNT" and self.download_count is None:
                self.download_count = m.count
                out.extend(self._pack(M.MAVLink_mission_request_int_message(self.target, 1, i, 0))
                           for i in range(m.count))
            elif kind == "MISSION_ITEM_INT" and self.download_count is not None:
                self.download[m.seq] = m.command
                if len(self.download) == self.download_count:
                    out.append(self._pack(M.MAVLink_mission_ack_message(self.target, 1, M.MAV_MISSION_ACCEPTED, 0)))
        return out + self._due()

    def _due(self) -> list[bytes]:
        t, nxt, out = self.t_s, self._next, []
        if t >= nxt["heartbeat"]:
            nxt["heartbeat"] = t + 0.5
            out.append(self._pack(M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)))
        if not self.truth_asked:  # the ground truth, which no link sends unasked
            self.truth_asked = True
            out.append(self._command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, 20_000))
        if t >= nxt["param_set"]:  # the case: a PARAM_SET and a COMMAND_LONG in one datagram
            nxt["param_set"] = t + 0.5
            value = round(1.0 + 0.01 * (len(self.param_sets) % 100), 4)
            self.param_sets.append(value)
            out.append(self._pack(M.MAVLink_param_set_message(self.target, 1, b"MIS_TAKEOFF_ALT", value,
                                                              M.MAV_PARAM_TYPE_REAL32))
                       + self._command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
        if t >= nxt["list"]:
            nxt["list"] = t + 7.0
            self.lists += 1
            self.listed.append(set())
            out.append(self._pack(M.MAVLink_param_request_list_message(self.target, 1)))
        if t >= nxt["ping"]:
            nxt["ping"] = t + 2.0
            self.pings += 1
            out.append(self._pack(M.MAVLink_ping_message(int(t * 1e6), self.pings, 0, 0)))
        if t >= 3.0 and self.interval_changes == 0 or t >= 20.0 and self.interval_changes == 1:
            interval = 20_000 if self.interval_changes == 0 else 0
            self.interval_changes += 1
            out.append(self._command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, interval))
        if t >= 4.0 and self.upload == "idle":
            self.upload = "sent"
            out.append(self._pack(M.MAVLink_mission_count_message(self.target, 1, len(self.items), 0)))
        if self.fly and t >= 8.0 and not self.armed and not self.took_off and t >= nxt.get("arm", 0.0):
            nxt["arm"] = t + 1.0
            out.append(self._command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1))
        if self.fly and self.armed and not self.took_off:
            self.took_off = True
            out.append(self._command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), float("nan"), float("nan"), 1.5))
        if self.fly and t >= 30.0 and self.took_off and not self.landed:
            self.landed = True
            out.append(self._command(M.MAV_CMD_NAV_LAND, 0, 0, 0, float("nan"), float("nan"), float("nan"), 0.0))
        return out

    def missing(self) -> list[str]:
        """What did not get its answer (the last two requests of each kind may still be in flight)."""
        problems = []
        unanswered = [v for v in self.param_sets[:-2] if v not in self.echoes]
        if unanswered:
            problems.append(f"PARAM_SET without its echo: {unanswered}")
        if self.acks < self.commands - 2:
            problems.append(f"{self.commands} commands, {self.acks} ACKs")
        if self.pongs < self.pings - 1:
            problems.append(f"{self.pings} pings, {self.pongs} answers")
        complete = [len(s) for s in self.listed[:-1]]
        if not complete or any(n != self.param_count for n in complete):
            problems.append(f"parameter lists incomplete: {complete} of {self.param_count}")
        if self.upload != "accepted":
            problems.append(f"mission upload {self.upload}")
        if [self.download.get(i) for i in range(len(self.items))] != [c for c, *_ in self.items]:
            problems.append(f"mission download {self.download}")
        if self.fly and not (self.took_off and self.landed):
            problems.append(f"flight: took off {self.took_off}, landed {self.landed}")
        return problems
