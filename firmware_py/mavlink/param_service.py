"""The MAVLink parameter protocol over a :class:`~firmware_py.params.ParamStore`.

Served exactly as declared: index = declaration order, ``int`` parameters as
MAV_PARAM_TYPE_INT32 and ``float`` ones as MAV_PARAM_TYPE_REAL32, encoded *bytewise*
(the int's four bytes travel in the float field, as QGroundControl, MAVProxy and MAVSDK
expect from an autopilot that advertises MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE).

A PARAM_SET is applied through :meth:`ParamStore.set`, so the declared range is enforced
and observers run (the controller re-designs its LQR gains when a weight changes; a refused
design rolls the change back). A set that is unknown, of the wrong type, out of range or
refused is answered with PARAM_ERROR and a PARAM_VALUE that echoes the unchanged value
(unknown names get PARAM_ERROR only), plus a STATUSTEXT saying why. An accepted set is
announced with PARAM_VALUE on every link.

A PARAM_REQUEST_LIST queues the whole list for the link it came on, sent a few per poll;
repeated requests while a list is being sent do not restart it (so a flood of requests
cannot multiply the traffic).
"""

from __future__ import annotations

import logging
import struct

from .dialect import mavlink

__all__ = ["ParamService", "encode_value", "decode_value", "param_table_markdown"]

log = logging.getLogger(__name__)

_INT32 = mavlink.MAV_PARAM_TYPE_INT32
_REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
#: PARAM_VALUEs sent per poll and link while a list is being sent.
LIST_BURST = 20


def encode_value(value: float | int, kind: str) -> tuple[float, int]:
    """(wire float, MAV_PARAM_TYPE) of a value, bytewise for integers."""
    if kind == "int":
        return struct.unpack("<f", struct.pack("<i", int(value)))[0], _INT32
    return float(value), _REAL32


def decode_value(wire: float, param_type: int) -> float | int:
    """The value a PARAM_SET carries (bytewise for integer types)."""
    raw = struct.pack("<f", wire)
    if param_type == _INT32:
        return struct.unpack("<i", raw)[0]
    if param_type == mavlink.MAV_PARAM_TYPE_UINT32:
        return struct.unpack("<I", raw)[0]
    if param_type in (mavlink.MAV_PARAM_TYPE_INT16, mavlink.MAV_PARAM_TYPE_UINT16):
        fmt = "<h" if param_type == mavlink.MAV_PARAM_TYPE_INT16 else "<H"
        return struct.unpack(fmt, raw[:2])[0]
    if param_type in (mavlink.MAV_PARAM_TYPE_INT8, mavlink.MAV_PARAM_TYPE_UINT8):
        fmt = "<b" if param_type == mavlink.MAV_PARAM_TYPE_INT8 else "<B"
        return struct.unpack(fmt, raw[:1])[0]
    return wire


def _name(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return raw.split("\x00", 1)[0]


class ParamService:
    """Answers PARAM_REQUEST_LIST, PARAM_REQUEST_READ and PARAM_SET.

    Parameters
    ----------
    service : GcsService
        The owner (links, STATUSTEXT, counters).
    store : ParamStore
    """

    def __init__(self, service, store) -> None:
        self.service = service
        self.store = store
        self.names = store.names()
        self.index = {n: i for i, n in enumerate(self.names)}
        self._queues: dict[str, tuple[object, list[int]]] = {}
        self.rejected = 0
        self.accepted = 0

    def value_message(self, name: str):
        """PARAM_VALUE of one parameter."""
        definition = self.store.defs[name]
        wire, ptype = encode_value(self.store[name], definition.kind)
        return mavlink.MAVLink_param_value_message(name.encode("ascii"), wire, ptype, len(self.names),
                                                   self.index[name])

    # ------------------------------------------------------------------ requests
    def handle_request_list(self, link, addr, msg) -> None:
        """Queue the whole list for ``link``."""
        if link.name in self._queues and self._queues[link.name][1]:
            return
        self._queues[link.name] = (link, list(range(len(self.names))))

    def handle_request_read(self, link, addr, msg) -> None:
        """Answer one parameter, by index or (index -1) by name."""
        if msg.param_index >= 0:
            if msg.param_index >= len(self.names):
                self._error(link, addr, msg, "", msg.param_index, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST,
                            f"no parameter with index {msg.param_index}")
                return
            name = self.names[msg.param_index]
        else:
            name = _name(msg.param_id)
            if name not in self.index:
                self._error(link, addr, msg, name, -1, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST,
                            f"unknown parameter {name}")
                return
        link.send(self.value_message(name), addr)

    def handle_set(self, link, addr, msg) -> None:
        """Validate and apply a PARAM_SET; echo the result."""
        name = _name(msg.param_id)
        if name not in self.index:
            self._error(link, addr, msg, name, -1, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST,
                        f"unknown parameter {name}")
            return
        definition = self.store.defs[name]
        expected = _INT32 if definition.kind == "int" else _REAL32
        if msg.param_type != expected:
            self._reject(link, addr, msg, name, f"{name}: type {msg.param_type} sent, {expected} expected")
            return
        value = decode_value(msg.param_value, msg.param_type)
        old = self.store[name]
        try:
            self.store.set(name, value)
        except Exception as exc:  # ParamError, or an observer refusing (e.g. an LQR DesignError)
            self._reject(link, addr, msg, name, f"{name} not set: {exc}")
            return
        self.accepted += 1
        if self.store[name] != old:
            log.info("parameter %s: %r -> %r", name, old, self.store[name])
        self.service.broadcast(self.value_message(name))

    def _reject(self, link, addr, msg, name: str, text: str) -> None:
        self._error(link, addr, msg, name, self.index[name], mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE, text)
        link.send(self.value_message(name), addr)

    def _error(self, link, addr, msg, name: str, index: int, code: int, text: str) -> None:
        self.rejected += 1
        log.warning("PARAM request refused: %s", text)
        self.service.statustext(mavlink.MAV_SEVERITY_WARNING, text, link=link, addr=addr)
        link.send(mavlink.MAVLink_param_error_message(msg.get_srcSystem(), msg.get_srcComponent(),
                                                      name.encode("ascii", errors="replace")[:16], index, code),
                  addr)

    # ------------------------------------------------------------------ pacing
    def poll(self) -> None:
        """Send the next few PARAM_VALUEs of every list in progress."""
        if not self._queues:
            return
        for key in list(self._queues):
            link, pending = self._queues[key]
            for _ in range(min(LIST_BURST, len(pending))):
                link.send(self.value_message(self.names[pending.pop(0)]))
            self.service.send_soon()
            if not pending:
                del self._queues[key]


def param_table_markdown(store) -> str:
    """A Markdown table of every served parameter (name, type, default, range, unit, description)."""
    rows = ["| index | name | type | default | min | max | unit | group | description |",
            "|---:|---|---|---:|---:|---:|---|---|---|"]
    for i, name in enumerate(store.names()):
        d = store.defs[name]
        rows.append(f"| {i} | `{name}` | {'INT32' if d.kind == 'int' else 'REAL32'} | {d.default:g} | "
                    f"{d.minimum:g} | {d.maximum:g} | {d.unit} | {d.group} | {d.description} |")
    return "\n".join(rows) + "\n"

