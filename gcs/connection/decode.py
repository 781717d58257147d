"""MAVLink 2 datagrams into pymavlink messages, faster than pymavlink's byte parser.

A lockstep SITL at full speed sends a ground station some 5,000 messages per second of wall
clock; pymavlink's ``parse_buffer`` spends about 20 µs on each (byte-wise framing, then a
generic decode that loops over the fields of every message). :func:`decode_datagram` frames a
datagram of unsigned MAVLink 2 frames itself and decodes each with a plan made once per message
type (its unpacker, the field order, its arrays and strings), giving the very messages
pymavlink would: the same class, field values, header, frame bytes and CRC. At the first frame
it does not take (MAVLink 1, signed, an unknown message id, a bad length or CRC) it hands the
rest of the datagram to pymavlink's parser, which then behaves exactly as before (robust
parsing, ``BAD_DATA`` for what it cannot frame).
"""

from __future__ import annotations

import operator
import struct
from typing import Any, Callable

from firmware_py.mavlink.dialect import mavlink, reset_parser

__all__ = ["decode_datagram"]

try:
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx
except ImportError:  # pymavlink's own CRC (pure Python) then
    def _mcrf4xx(buf: bytes, initial: int) -> int:
        return mavlink.x25crc(bytearray(buf)).crc

_STX_V2 = mavlink.PROTOCOL_MARKER_V2
_HEADER = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sysid, compid, msgid low 16, high 8
_HEADER_LEN = 10
_CRC_LEN = 2


class _Plan:
    """How to decode one message type (made from its pymavlink class once)."""

    __slots__ = ("cls", "unpack", "size", "extra", "assemble", "strings")

    def __init__(self, cls: Any) -> None:
        self.cls = cls
        self.unpack = cls.unpacker.unpack
        self.size = cls.unpacker.size
        self.extra = bytes((cls.crc_extra,))
        zeros = self.unpack(bytes(self.size))
        self.assemble = _assembler(cls, zeros)
        probe = self.assemble(zeros)
        self.strings = tuple(i for i, value in enumerate(probe) if isinstance(value, bytes))


def _assembler(cls: Any, probe: tuple) -> Callable[[tuple], list]:
    """The fields in their declared order from the unpacked tuple, arrays as lists (pymavlink's rule).

    pymavlink works this out for every message it decodes; here it becomes one expression per
    message type (``probe``, an unpacked zero payload, tells a string from an array).
    """
    orders, lengths = list(cls.orders), list(cls.lengths)
    if sum(lengths) == len(lengths):  # no arrays: a reordering
        if len(orders) == 1:
            first = orders[0]
            return lambda t: [t[first]]
        getter = operator.itemgetter(*orders)
        return lambda t: list(getter(t))
    items = []
    for order in orders:
        tip, length = sum(lengths[:order]), lengths[order]
        scalar = length == 1 or isinstance(probe[tip], bytes)
        items.append(f"t[{tip}]" if scalar else f"list(t[{tip}:{tip + length}])")
    return eval(f"lambda t: [{', '.join(items)}]", {"list": list})  # noqa: S307 (our own expression)


_PLANS: dict[int, _Plan | None] = {}


def _plan(msg_id: int) -> _Plan | None:
    try:
        return _PLANS[msg_id]
    except KeyError:
        cls = mavlink.mavlink_map.get(msg_id)
        plan = _PLANS[msg_id] = _Plan(cls) if cls is not None else None
        return plan


def decode_datagram(data: bytes, parser: mavlink.MAVLink) -> list:
    """The messages of one datagram, in order, as ``parser.parse_buffer`` after a reset gives them.

    Parameters
    ----------
    data : bytes
        One datagram: whole frames (a truncated one at the end is dropped, as by pymavlink).
    parser : pymavlink MAVLink
        Takes over from the first frame this decoder does not (reset first, then
        ``parse_buffer`` of the rest); if it checks signatures (a secret key is set) it parses
        the whole datagram, since only it knows which unsigned frames to accept.

    Returns
    -------
    list
        pymavlink messages (``BAD_DATA`` among them where pymavlink made some).
    """
    out = []
    n = len(data)
    i = 0
    header = _HEADER.unpack_from
    while parser.signing.secret_key is None and n - i >= _HEADER_LEN + _CRC_LEN and data[i] == _STX_V2:
        _, mlen, incompat, compat, seq, sysid, compid, low, high = header(data, i)
        end = i + _HEADER_LEN + mlen
        if incompat or end + _CRC_LEN > n:
            break
        msg_id = low | high << 16
        plan = _PLANS.get(msg_id) or _plan(msg_id)
        if plan is None:
            break
        crc = data[end] | data[end + 1] << 8
        if _mcrf4xx(data[i + 1:end] + plan.extra, 0xFFFF) != crc:
            break
        payload = data[i + _HEADER_LEN:end]
        if mlen < plan.size:
            payload += bytes(plan.size - mlen)
        elif mlen > plan.size:
            payload = payload[:plan.size]
        fields = plan.assemble(plan.unpack(payload))
        for k in plan.strings:
            fields[k] = fields[k].rstrip(b"\x00")
        msg = plan.cls(*fields)
        frame = bytearray(data[i:end + _CRC_LEN])
        msg._signed = False
        msg._msgbuf = frame
        msg._payload = frame[6:-_CRC_LEN]
        msg._crc = crc
        msg._header = mavlink.MAVLink_header(msg_id, incompat, compat, mlen, seq, sysid, compid)
        out.append(msg)
        i = end + _CRC_LEN
    if i < n:
        reset_parser(parser)
        out.extend(parser.parse_buffer(data[i:]) or [])
    return out
