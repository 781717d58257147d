"""MAVLink 2 framing without pymavlink objects: :class:`Packer` and :class:`DatagramParser`.

A message is ``(message id, wire values)``, the field values in payload order; the frames
are byte for byte what pymavlink packs (pymavlink objects cost about 10 µs per message
and frame, this about 1 µs; :func:`pymavlink_message` converts for the ground-station
links). The hot paths run in C where it was built (``_framing_native.c``, written by hand:
byte layout, not arithmetic); bad input is counted in :class:`LinkStats`, never fatal.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Iterable

from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.generator import mavcrc

from firmware_py.codegen import load_native

__all__ = ["DatagramParser", "LinkStats", "NATIVE_CODEC", "Packer", "WIRE_MESSAGE_IDS", "crc16", "pymavlink_message"]

#: MAVLink 2 framing: magic, then length, incompatibility and compatibility flags, sequence,
#: system, component, 24-bit message id; payload; CRC-16/MCRF4XX over all but the magic and
#: the message's CRC extra byte; a signature if flagged.
_MAGIC_V2 = mavlink2.PROTOCOL_MARKER_V2
_MAGIC_V1 = mavlink2.PROTOCOL_MARKER_V1
_HEADER_V2_LEN = mavlink2.HEADER_LEN_V2
_HEADER_V1_LEN = mavlink2.HEADER_LEN_V1
_CRC = struct.Struct("<H")
_CRC_LEN = 2
_SIGNATURE_LEN = mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN
_IFLAG_SIGNED = mavlink2.MAVLINK_IFLAG_SIGNED
_MIN_FRAME_V2 = _HEADER_V2_LEN + _CRC_LEN
_MIN_FRAME_V1 = _HEADER_V1_LEN + _CRC_LEN
#: Payload layout and CRC extra byte of every message of the dialect (pymavlink's tables).
_LAYOUTS = {msg_id: cls.unpacker for msg_id, cls in mavlink2.mavlink_map.items()}
_CRC_EXTRA = {msg_id: bytes((cls.crc_extra,)) for msg_id, cls in mavlink2.mavlink_map.items()}
#: The messages :class:`Packer` can frame (the common dialect's).
WIRE_MESSAGE_IDS = frozenset(_LAYOUTS)
_TRUNCATED: dict[int, list] = {}


def _load_codec():
    """The compiled framing (``firmware_py.interface._framing_native``) with the dialect's layouts, or None."""
    module = load_native("firmware_py.interface._framing_native", Path(__file__).with_name("_framing_native.c"),
                         "the sim link's framing", version_attr="codec_version")
    if module is not None:
        module.init({msg_id: (layout.format, _CRC_EXTRA[msg_id][0]) for msg_id, layout in _LAYOUTS.items()})
    return module


#: The compiled :meth:`Packer.pack` and fast path of :meth:`DatagramParser.parse`, or None
#: (then both run in Python, with the same results).
NATIVE_CODEC = _load_codec()
#: Headers a :class:`Packer` keeps per message id (4 payload lengths' worth of sequence numbers).
_HEADERS_KEPT = 1024
_FIELD = re.compile(r"(\d*)([a-zA-Z?])")


def _truncated_layouts(layout: struct.Struct) -> list[tuple[struct.Struct | None, tuple | bytes]]:
    """How to unpack each length ``n`` of a payload cut short (``0 <= n <= layout.size``).

    Entry ``n`` is ``(prefix layout, zero values of the fields after it)`` when the first
    ``n`` bytes unpack by a layout to the leading values: ``n`` ends a field, or cuts an
    integer field to 1, 2 or 4 bytes (the cut bytes are zero, so the shorter unsigned
    integer has its value; HIL_SENSOR.fields_updated usually comes so). Otherwise it is
    ``(None, zero bytes to pad the payload with)``. Either way the values equal
    ``layout.unpack(payload + bytes(layout.size - n))``.
    """
    size = layout.size
    zeros = layout.unpack(bytes(size))
    out: list = [(None, bytes(size - n)) for n in range(size + 1)]
    fmt, values = "<", 0
    out[0] = (struct.Struct(fmt), zeros)
    for count, code in _FIELD.findall(layout.format[1:]):
        count = int(count or 1)
        for field in [f"{count}s"] if code == "s" else [code] * count:
            offset = struct.calcsize(fmt)
            width = struct.calcsize("<" + field)
            if code not in "sfd":
                for cut, short in ((1, "B"), (2, "H"), (4, "I")):
                    if cut < width:
                        out[offset + cut] = (struct.Struct(fmt + short), zeros[values + 1:])
            fmt += field
            values += 1
            out[offset + width] = (struct.Struct(fmt), zeros[values:])
    if struct.calcsize(fmt) != size:
        raise ValueError(f"payload layout {layout.format!r} not understood")
    return out


def _truncated(msg_id: int) -> list:
    """:func:`_truncated_layouts` of a message, built once."""
    out = _TRUNCATED.get(msg_id)
    if out is None:
        out = _TRUNCATED[msg_id] = _truncated_layouts(_LAYOUTS[msg_id])
    return out


def _crc16_python(data: bytes, crc: int) -> int:
    """pymavlink's pure-Python CRC-16/MCRF4XX (when fastcrc is not installed)."""
    acc = mavcrc.x25crc()
    acc.crc = crc
    acc.accumulate(data)
    return acc.crc


#: CRC-16/MCRF4XX of ``(data, initial value)``: fastcrc's, as pymavlink uses it.
_crc16 = mavcrc.mcrf4xx or _crc16_python
#: The frame checksum, for code that finishes frames itself (signing, firmware_py.mavlink.signing).
crc16 = _crc16


def _crc_steps(byte: int) -> list[int]:
    """The CRC of one more byte: ``crc >> 8 ^ steps[crc & 0xFF]`` is ``_crc16(bytes((byte,)), crc)``."""
    out = []
    for low in range(256):
        tmp = low ^ byte
        tmp = (tmp ^ tmp << 4) & 0xFF
        out.append(tmp << 8 ^ tmp << 3 ^ tmp >> 4)
    return out



def pymavlink_message(msg_id: int, values: tuple):
    """The pymavlink message object of wire values (to hand them on to pymavlink users).

    Parameters
    ----------
    msg_id : int
    values : tuple
        Field values in wire order (see :class:`Packer`).

    Returns
    -------
    MAVLink_message
    """
    cls = mavlink2.mavlink_map[msg_id]
    fields_by_name = {}
    i = 0
    for name, length in zip(cls.ordered_fieldnames, cls.array_lengths):
        value = values[i]
        if isinstance(value, bytes):
            fields_by_name[name] = value.rstrip(b"\0")
            i += 1
        elif length:
            fields_by_name[name] = list(values[i:i + length])
            i += length
        else:
            fields_by_name[name] = value
            i += 1
    return cls(**fields_by_name)


class Packer:
    """MAVLink 2 framing for one sender: its system and component id and sequence number.

    A message is ``(message id, wire values)``: the field values in the order of the
    message's MAVLink 2 payload (pymavlink's ``unpacker`` layout: fields sorted by type
    size, extensions last, arrays flattened, a char array as one ``bytes``). Frames are
    unsigned, with the payload's trailing zero bytes cut as MAVLink 2 prescribes: byte
    for byte what pymavlink packs for the same message and sequence number.

    Per message id, payload length and sequence number it keeps the header bytes and
    their CRC, so that a message costs one ``pack`` of its payload, one CRC over the
    payload alone and a table step for the CRC extra byte.

    Parameters
    ----------
    system : int
    component : int
    cache_headers : bool
        Keep the headers (up to 1024 per message id). Off for a sender of many kinds of
        message, each sent seldom (a ground-station link): there the cache would fill
        for an hour and save little.
    native : bool
        Frame with :data:`NATIVE_CODEC` where it is built (same bytes; False: Python only,
        for tests). A message the compiled code refuses is framed in Python, which gives
        struct's result or error.
    """

    def __init__(self, system: int, component: int, cache_headers: bool = True, native: bool = True) -> None:
        for name, value in (("system", system), ("component", component)):
            if not 0 <= value <= 255:
                raise ValueError(f"{name} id must be within [0, 255], got {value!r}")
        self._system = system
        self._component = component
        self._cache_headers = cache_headers
        self._codec = NATIVE_CODEC if native else None
        self.seq = 0
        #: Per message id: (layout, CRC steps of its extra byte, {payload length << 8 |
        #: sequence number: (header bytes, CRC of the header without the magic byte)}).
        self._encodings: dict[int, tuple] = {}

    @property
    def system(self) -> int:
        """System id of the sender."""
        return self._system

    @property
    def component(self) -> int:
        """Component id of the sender."""
        return self._component

    def _encoding(self, msg_id: int) -> tuple:
        enc = self._encodings[msg_id] = (_LAYOUTS[msg_id], _crc_steps(_CRC_EXTRA[msg_id][0]), {})
        return enc

    def _header(self, msg_id: int, key: int) -> tuple[bytes, int]:
        headers = self._encodings[msg_id][2]
        if len(headers) >= _HEADERS_KEPT:
            headers.clear()  # a message of many lengths (text): keep the memory bounded
        head = bytes((_MAGIC_V2, key >> 8, 0, 0, key & 0xFF, self._system, self._component, msg_id & 0xFF,
                      (msg_id >> 8) & 0xFF, msg_id >> 16))
        out = (head, _crc16(head[1:], 0xFFFF))
        if self._cache_headers:
            headers[key] = out
        return out

    def pack(self, messages: Iterable[tuple[int, tuple]]) -> bytes:
        """Pack messages into one datagram, one sequence number each."""
        codec = self._codec
        if codec is not None and messages.__class__ in (list, tuple):
            try:
                data, self.seq = codec.pack(self._system, self._component, self.seq & 0xFF, messages)
                return data
            except Exception:  # noqa: BLE001 - a value the compiled code does not take: struct decides
                pass
        return self._pack_python(messages)

    def _pack_python(self, messages: Iterable[tuple[int, tuple]]) -> bytes:
        parts = []
        seq = self.seq & 0xFF
        encodings = self._encodings
        for msg_id, values in messages:
            layout, extra_steps, headers = encodings.get(msg_id) or self._encoding(msg_id)
            payload = layout.pack(*values).rstrip(b"\0") or b"\0"
            key = len(payload) << 8 | seq
            head, crc = headers.get(key) or self._header(msg_id, key)
            crc = _crc16(payload, crc)
            parts += (head, payload, _CRC.pack(crc >> 8 ^ extra_steps[crc & 0xFF]))
            seq = (seq + 1) & 0xFF
        self.seq = seq
        return b"".join(parts)



@dataclass
class LinkStats:
    """Counters of one end of the sim link (bad input is counted, never fatal).

    Attributes
    ----------
    datagrams_in, datagrams_out : int
        Datagrams received and sent (re-sends included, injected drops excluded).
    malformed : int
        Datagrams with bytes that are no valid MAVLink frame: garbage, bad CRC,
        truncated or oversized frames.
    not_mavlink2 : int
        MAVLink 1 frames.
    wrong_system : int
        Valid frames from another system or component.
    unexpected_message : int
        Valid frames with a message id this end does not take on the sim link.
    foreign_source : int
        Datagrams with valid frames from an address that is not the peer.
    incomplete : int
        Frame datagrams without the parts of a frame (autopilot end).
    duplicates : int
        Frames or answers seen again (re-sends), detected by ``time_usec``.
    stale : int
        Frames or answers older than the current one.
    resent : int
        Datagrams sent again after the re-send timeout (vehicle end) or answers sent
        again for a duplicate frame (autopilot end).
    injected_drops : int
        Outgoing datagrams dropped on purpose (test-only loss injection).
    send_errors : int
        Sends the operating system refused.
    """

    datagrams_in: int = 0
    datagrams_out: int = 0
    malformed: int = 0
    not_mavlink2: int = 0
    wrong_system: int = 0
    unexpected_message: int = 0
    foreign_source: int = 0
    incomplete: int = 0
    duplicates: int = 0
    stale: int = 0
    resent: int = 0
    injected_drops: int = 0
    send_errors: int = 0

    @property
    def bad_input(self) -> int:
        """Everything ignored as bad input."""
        return (self.malformed + self.not_mavlink2 + self.wrong_system + self.unexpected_message
                + self.foreign_source + self.incomplete)

    def as_dict(self) -> dict:
        """All counters, plus ``bad_input``."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["bad_input"] = self.bad_input
        return out


class DatagramParser:
    """Parse one datagram at a time; keep only valid input from the peer, count the rest.

    Each datagram is parsed on its own, so a truncated frame never swallows the start of
    the next datagram. The checks are pymavlink's robust parsing, in its order: bytes
    that start no frame, a bad CRC, unknown incompatibility flags or a frame cut short
    make the datagram ``malformed`` (once); a valid MAVLink 1 frame is ``not_mavlink2``;
    a message id outside the dialect or not taken on this end is ``unexpected_message``;
    a valid frame from another system or component is ``wrong_system``. Signatures are
    not checked (the sim link does not sign).

    A datagram of unsigned MAVLink 2 frames that are all valid, from the peer and taken
    on this end (what the peer sends every frame) takes a fast path: one lookup of the
    header's system, component and message id per frame, the CRC, and an unpack of the
    payload as it came (compiled, :data:`NATIVE_CODEC`, where it is built). Anything else
    is parsed again from its start by the checks above, so every result and counter is
    theirs.

    Parameters
    ----------
    system : int
        System id the peer must use.
    component : int
        Component id the peer must use.
    accepted : iterable of int
        Message ids taken on this end; any other valid message is counted and dropped.
    stats : LinkStats
    native : bool
        Take the fast path in compiled code where it is built (False: Python only, for tests).
    """

    def __init__(self, system: int, component: int, accepted: Iterable[int], stats: LinkStats,
                 native: bool = True) -> None:
        self._system = system
        self._component = component
        self._accepted = frozenset(accepted)
        self._codec = NATIVE_CODEC if native and 0 <= system <= 255 and 0 <= component <= 255 else None
        unknown = self._accepted - _LAYOUTS.keys()
        if unknown:
            raise ValueError(f"message ids {sorted(unknown)} are not in the MAVLink dialect")
        self.stats = stats
        #: Header bytes 5-9 (system, component, message id) of a frame the fast path takes:
        #: (message id, layout, CRC extra byte, how to unpack each of the 256 payload lengths:
        #: :func:`_truncated_layouts`, then the layout itself for payloads longer than it).
        #: Only the Python fast path uses it.
        self._fast: dict[bytes, tuple] = {}
        if self._codec is None and 0 <= system <= 255 and 0 <= component <= 255:
            for msg_id in self._accepted:
                layout = _LAYOUTS[msg_id]
                truncated = _truncated(msg_id)
                key = bytes((system, component, msg_id & 0xFF, (msg_id >> 8) & 0xFF, msg_id >> 16))
                self._fast[key] = (msg_id, layout, _CRC_EXTRA[msg_id],
                                   truncated + [(layout, ())] * (256 - len(truncated)))

    @property
    def system(self) -> int:
        """System id the peer must use."""
        return self._system

    @property
    def component(self) -> int:
        """Component id the peer must use."""
        return self._component

    @property
    def accepted(self) -> frozenset[int]:
        """Message ids taken on this end."""
        return self._accepted

    def parse(self, data: bytes) -> list[tuple[int, tuple]]:
        """The valid, accepted messages of one datagram as ``(message id, wire values)``, in order."""
        if data.__class__ is not bytes:
            data = bytes(data)
        codec = self._codec
        if codec is not None:
            out = codec.parse(data, self._system, self._component, self._accepted)
            return out if out is not None else self._parse(data)
        fast = self._fast
        out = []
        end = len(data)
        pos = 0
        while pos < end:
            entry = fast.get(data[pos + 5:pos + 10])
            if entry is None or data[pos] != _MAGIC_V2 or data[pos + 2]:
                return self._parse(data)
            start = pos + _HEADER_V2_LEN
            crc_at = start + data[pos + 1]
            pos = crc_at + _CRC_LEN
            if pos > end:
                return self._parse(data)
            msg_id, layout, extra, truncated = entry
            if _crc16(data[start - 9:crc_at] + extra, 0xFFFF) != data[crc_at] | data[crc_at + 1] << 8:
                return self._parse(data)
            prefix, rest = truncated[crc_at - start]
            if prefix is None:
                out.append((msg_id, layout.unpack(data[start:crc_at] + rest)))
            else:
                out.append((msg_id, prefix.unpack_from(data, start) + rest))
        return out

    def _parse(self, data: bytes) -> list[tuple[int, tuple]]:
        """:meth:`parse` by the general checks, counting every bad input."""
        stats = self.stats
        accepted = self._accepted
        out = []
        end = len(data)
        pos = 0
        malformed = False
        while pos < end:
            magic = data[pos]
            if magic == _MAGIC_V2:
                if pos + _MIN_FRAME_V2 > end:
                    malformed = True
                    break
                length, flags = data[pos + 1], data[pos + 2]
                crc_at = pos + _HEADER_V2_LEN + length
                after = crc_at + _CRC_LEN + (_SIGNATURE_LEN if flags & _IFLAG_SIGNED else 0)
                if after > end:
                    malformed = True
                    break
                msg_id = data[pos + 7] | data[pos + 8] << 8 | data[pos + 9] << 16
                extra = _CRC_EXTRA.get(msg_id)
                if flags & ~_IFLAG_SIGNED:
                    malformed = True
                elif extra is None:
                    stats.unexpected_message += 1
                elif _crc16(data[pos + 1:crc_at] + extra, 0xFFFF) != data[crc_at] | data[crc_at + 1] << 8:
                    malformed = True
                elif data[pos + 5] != self._system or data[pos + 6] != self._component:
                    stats.wrong_system += 1
                elif msg_id not in accepted:
                    stats.unexpected_message += 1
                else:
                    layout = _LAYOUTS[msg_id]
                    payload = data[pos + _HEADER_V2_LEN:crc_at]
                    if length < layout.size:
                        payload += bytes(layout.size - length)
                    out.append((msg_id, layout.unpack_from(payload)))
                pos = after
            elif magic == _MAGIC_V1:
                if pos + _MIN_FRAME_V1 > end:
                    malformed = True
                    break
                crc_at = pos + _HEADER_V1_LEN + data[pos + 1]
                if crc_at + _CRC_LEN > end:
                    malformed = True
                    break
                extra = _CRC_EXTRA.get(data[pos + 5])
                crc = data[crc_at] | data[crc_at + 1] << 8
                if extra is None or _crc16(data[pos + 1:crc_at] + extra, 0xFFFF) == crc:
                    stats.not_mavlink2 += 1
                else:
                    malformed = True
                pos = crc_at + _CRC_LEN
            else:
                malformed = True
                pos += 1
                while pos < end and data[pos] != _MAGIC_V2 and data[pos] != _MAGIC_V1:
                    pos += 1
        if malformed:
            stats.malformed += 1
        return out
