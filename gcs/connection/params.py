"""The parameter protocol: PARAM_REQUEST_READ and PARAM_SET, confirmed by the vehicle's PARAM_VALUE.

Integer parameters travel bytewise in PARAM_VALUE's float (MAV_PARAM_TYPE_INT32 and the
others, as PX4 sends them): :func:`encode_param` and :func:`decode_param` convert. A set
value is confirmed by the vehicle's PARAM_VALUE; a PARAM_ERROR or a different value is a
refusal, reported with the vehicle's STATUSTEXT reason.
"""

from __future__ import annotations

import math
import struct
from typing import Callable, Mapping

from firmware_py.mavlink.dialect import mavlink

from .errors import ParamError, enum_name
from .session import Session

__all__ = ["Params", "decode_param", "encode_param"]

_PARAM_INT_FORMATS = {
    mavlink.MAV_PARAM_TYPE_UINT8: "<B", mavlink.MAV_PARAM_TYPE_INT8: "<b",
    mavlink.MAV_PARAM_TYPE_UINT16: "<H", mavlink.MAV_PARAM_TYPE_INT16: "<h",
    mavlink.MAV_PARAM_TYPE_UINT32: "<I", mavlink.MAV_PARAM_TYPE_INT32: "<i",
}


def decode_param(msg) -> float | int:
    """The value of a PARAM_VALUE (an integer type decoded from the float's bytes)."""
    fmt = _PARAM_INT_FORMATS.get(msg.param_type)
    if fmt is None:
        return float(msg.param_value)
    raw = struct.pack("<f", msg.param_value)
    return struct.unpack(fmt, raw[:struct.calcsize(fmt)])[0]


def encode_param(value: float, param_type: int) -> float:
    """The PARAM_SET float carrying ``value`` of MAV_PARAM_TYPE ``param_type``.

    Raises
    ------
    ParamError
        A fractional value for an integer type.
    """
    fmt = _PARAM_INT_FORMATS.get(param_type)
    if fmt is None:
        return float(value)
    if float(value) != int(value):
        raise ParamError(f"an integer parameter cannot take {value!r}")
    raw = struct.pack(fmt, int(value)).ljust(4, b"\x00")
    return struct.unpack("<f", raw)[0]


class Params(Session):
    """The parameter protocol of a session."""

    def _param_exchange(self, name: str, send: Callable[[int], None], retry_s: float, retries: int):
        def match(m) -> bool:
            if not self._from_target(m):
                return False
            if m.get_type() == "PARAM_VALUE":
                return m.param_id == name
            return m.get_type() == "PARAM_ERROR" and m.param_id == name and self._for_us(m)

        with self._subscribe(match) as box:
            return self._exchange(send, box, lambda m: True, f"parameter {name}", retry_s, retries)

    def get_param(self, name: str, retry_s: float = 1.0, retries: int = 3) -> float | int:
        """Read parameter ``name`` (bytewise-encoded integers decoded).

        Raises
        ------
        ParamError
            Unknown to the vehicle, or no answer.
        """
        if len(name) > 16:
            raise ParamError(f"parameter names have at most 16 characters: {name!r}")

        def send(attempt: int) -> None:
            self.send(mavlink.MAVLink_param_request_read_message(self.target_system, self.target_component,
                                                                 name.encode("ascii"), -1))

        reply = self._param_exchange(name, send, retry_s, retries)
        if reply is None:
            raise ParamError(f"parameter {name}: no answer from the vehicle")
        if reply.get_type() == "PARAM_ERROR":
            raise ParamError(f"parameter {name}: {enum_name('MAV_PARAM_ERROR', reply.error)}")
        self._param_types[name] = int(reply.param_type)
        return decode_param(reply)

    def set_param(self, name: str, value: float, retry_s: float = 1.0, retries: int = 3) -> float | int:
        """Set parameter ``name`` and confirm the vehicle's PARAM_VALUE; return the new value.

        Raises
        ------
        ParamError
            Unknown, refused (out of range, wrong type: with the vehicle's reason), or not confirmed.
        """
        if name not in self._param_types:
            self.get_param(name, retry_s, retries)
        ptype = self._param_types[name]
        wire = encode_param(value, ptype)
        texts_before = len(self.state.texts)

        def send(attempt: int) -> None:
            self.send(mavlink.MAVLink_param_set_message(self.target_system, self.target_component, name.encode("ascii"),
                                                        wire, ptype))

        reply = self._param_exchange(name, send, retry_s, retries)
        if reply is None:
            raise ParamError(f"parameter {name}: PARAM_SET not confirmed by the vehicle")
        if reply.get_type() == "PARAM_ERROR":
            reason = self._reason(texts_before)
            raise ParamError(f"parameter {name} = {value!r} refused: {enum_name('MAV_PARAM_ERROR', reply.error)}"
                             f"{': ' + reason if reason else ''}")
        got = decode_param(reply)
        if not math.isclose(float(got), float(value), rel_tol=1e-6, abs_tol=1e-9):
            reason = self._reason(texts_before)
            raise ParamError(f"parameter {name} = {value!r} refused (still {got!r}){': ' + reason if reason else ''}")
        return got

    def set_params(self, values: Mapping[str, float]) -> None:
        """:meth:`set_param` each entry, in order."""
        for name, value in values.items():
            self.set_param(name, value)
