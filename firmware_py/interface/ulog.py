"""ULog encoding: PX4's self-describing binary log format, written from its specification.

A file is a 16-byte header (magic ``ULog\\x01\\x12\\x35``, version 1, the start time in
microseconds), a *definitions* section (flag bits ``B``, formats ``F``, information ``I`` /
``M``, parameters ``P`` and their defaults ``Q``) and a *data* section (subscriptions ``A``,
data ``D``, logged strings ``L``, parameter changes ``P``, sync markers ``S``, dropouts
``O``). Every message starts with ``uint16 msg_size`` (bytes after the 3-byte header) and
``uint8 msg_type``; everything is little-endian and packed (no alignment padding).

:class:`Topic` compiles one message format (``timestamp`` first, a ``uint64`` in
microseconds) into a :class:`struct.Struct` whose output *includes* the ``D`` message header,
so that logging a sample is one ``pack`` call. The functions ``*_message`` return the bytes
of one message; :class:`UlogWriter` puts them into a binary stream in the order the format
requires.
"""

from __future__ import annotations

import re
import struct
from typing import BinaryIO, Iterable, Sequence

__all__ = [
    "Batch", "FILE_MAGIC", "LOG_LEVELS", "SYNC_MAGIC", "Topic", "UlogError", "UlogWriter", "header_bytes", "info_message",
    "logging_message", "parameter_message",
]

#: The first 7 bytes of every ULog file, then the version byte.
FILE_MAGIC = b"ULog\x01\x12\x35"
FILE_VERSION = 1
#: Payload of a SYNC message.
SYNC_MAGIC = bytes((0x2F, 0x73, 0x13, 0x20, 0x25, 0x0C, 0xBB, 0x12))
#: ULog/syslog log levels by name (the ASCII digit is what the file holds).
LOG_LEVELS = {"emergency": 0, "alert": 1, "critical": 2, "error": 3, "warning": 4, "notice": 5, "info": 6,
              "debug": 7}

#: struct code of each ULog base type.
TYPE_CODES = {
    "int8_t": "b", "uint8_t": "B", "int16_t": "h", "uint16_t": "H", "int32_t": "i", "uint32_t": "I",
    "int64_t": "q", "uint64_t": "Q", "float": "f", "double": "d", "bool": "?", "char": "c",
}
_TYPE = re.compile(r"^([a-z0-9_]+)(?:\[(\d+)\])?$")
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_HEADER = struct.Struct("<HB")
_DATA_HEADER = "<HBH"


class UlogError(ValueError):
    """A message that the format cannot hold (bad name or type, too long)."""


def _message(kind: bytes, payload: bytes) -> bytes:
    if len(payload) > 0xFFFF:
        raise UlogError(f"ULog message {kind!r} of {len(payload)} bytes is over the 65535-byte limit")
    return _HEADER.pack(len(payload), kind[0]) + payload


def header_bytes(timestamp_us: int) -> bytes:
    """The 16-byte file header; ``timestamp_us`` is the vehicle time the log starts at."""
    return FILE_MAGIC + bytes((FILE_VERSION,)) + struct.pack("<Q", timestamp_us)


def flag_bits_message(compat: Sequence[int] = (0,) * 8, incompat: Sequence[int] = (0,) * 8) -> bytes:
    """FLAG_BITS (``B``): no appended data, no incompatible features."""
    return _message(b"B", bytes(compat) + bytes(incompat) + struct.pack("<3Q", 0, 0, 0))


def _key_value(type_name: str, key: str, value: object) -> tuple[bytes, bytes]:
    """The ``"type key"`` bytes and the encoded value of an information or parameter message."""
    if not _NAME.match(key):
        raise UlogError(f"ULog key {key!r} must be an identifier")
    if type_name == "char[]":
        data = str(value).encode("utf-8", "replace")
        return f"char[{len(data)}] {key}".encode(), data
    code = TYPE_CODES.get(type_name)
    if code is None or code == "c":
        raise UlogError(f"ULog information type {type_name!r} is not a base type")
    return f"{type_name} {key}".encode(), struct.pack("<" + code, value)


def info_message(key: str, value: object, type_name: str = "char[]") -> bytes:
    """INFORMATION (``I``): one key and value, e.g. ``info_message("sys_name", "mmc-birotor")``."""
    k, v = _key_value(type_name, key, value)
    return _message(b"I", bytes((len(k),)) + k + v)


def info_multiple_message(key: str, value: object, continued: bool = False, type_name: str = "char[]") -> bytes:
    """INFORMATION_MULTIPLE (``M``): a value of a key that may repeat (``continued`` joins it to the previous)."""
    k, v = _key_value(type_name, key, value)
    return _message(b"M", bytes((1 if continued else 0, len(k))) + k + v)


def parameter_message(name: str, value: float | int, is_int: bool) -> bytes:
    """PARAMETER (``P``): ``int32_t`` or ``float`` as PX4 stores them."""
    k, v = _key_value("int32_t" if is_int else "float", name, int(value) if is_int else float(value))
    return _message(b"P", bytes((len(k),)) + k + v)


def parameter_default_message(name: str, value: float | int, is_int: bool, default_types: int = 1) -> bytes:
    """PARAMETER_DEFAULT (``Q``); ``default_types`` bit 0: the system default, bit 1: the airframe's."""
    k, v = _key_value("int32_t" if is_int else "float", name, int(value) if is_int else float(value))
    return _message(b"Q", bytes((default_types, len(k))) + k + v)


def add_logged_message(msg_id: int, name: str, multi_id: int = 0) -> bytes:
    """SUBSCRIPTION (``A``): data of ``msg_id`` follow, in format ``name``."""
    return _message(b"A", struct.pack("<BH", multi_id, msg_id) + name.encode())


def logging_message(level: int, timestamp_us: int, text: str) -> bytes:
    """LOGGING (``L``): a logged string at syslog ``level`` (0 emergency ... 7 debug)."""
    return _message(b"L", struct.pack("<BQ", 0x30 + level, timestamp_us) + text.encode("utf-8", "replace"))


def sync_message() -> bytes:
    """SYNC (``S``): a marker a reader can resynchronise on after damage."""
    return _message(b"S", SYNC_MAGIC)


def dropout_message(duration_ms: int) -> bytes:
    """DROPOUT (``O``): ``duration_ms`` of data were lost."""
    return _message(b"O", struct.pack("<H", max(0, min(0xFFFF, int(duration_ms)))))


class Topic:
    """One logged message format and its compiled encoder.

    Parameters
    ----------
    name : str
        Message (topic) name, e.g. ``"vehicle_attitude"``.
    fields : sequence of (str, str)
        ``(type, name)`` pairs after ``timestamp``: ``("float[4]", "q")``, ``("uint8_t",
        "arming_state")``. ``timestamp`` (``uint64_t``, microseconds) is added first.
    description : str
        What the topic holds (documentation only).

    Attributes
    ----------
    msg_id : int
        Set by :meth:`UlogWriter.add_topic`.
    struct : struct.Struct
        Packs ``(msg_size, 'D', msg_id, timestamp, *values)`` into one whole DATA message.
    width : int
        Number of values after ``timestamp`` (array elements counted one by one).
    """

    def __init__(self, name: str, fields: Sequence[tuple[str, str]], description: str = "") -> None:
        if not _NAME.match(name):
            raise UlogError(f"ULog message name {name!r} must be an identifier")
        self.name = name
        self.description = description
        self.fields: tuple[tuple[str, str], ...] = (("uint64_t", "timestamp"), *fields)
        codes = []
        seen: set[str] = set()
        width = 0
        for type_name, field in self.fields:
            m = _TYPE.match(type_name)
            if m is None or m.group(1) not in TYPE_CODES or not _NAME.match(field):
                raise UlogError(f"{name}: bad field {type_name} {field}")
            if field in seen:
                raise UlogError(f"{name}: field {field} twice")
            seen.add(field)
            count = int(m.group(2) or 1)
            codes.append(f"{count}s" if m.group(1) == "char" else TYPE_CODES[m.group(1)] * count)
            width += 1 if m.group(1) == "char" else count
        self.payload_size = struct.calcsize("<" + "".join(codes))
        self.width = width - 1
        self._codes = "".join(codes)
        self.msg_id = -1
        self.struct: struct.Struct | None = None

    @property
    def format_text(self) -> str:
        """The FORMAT message body: ``name:type field;type field;...``."""
        return self.name + ":" + "".join(f"{t} {f};" for t, f in self.fields)

    def bind(self, msg_id: int) -> None:
        """Fix the message id and compile :attr:`struct`."""
        self.msg_id = msg_id
        self.struct = struct.Struct(_DATA_HEADER + self._codes)
        self.header = (self.payload_size + 2, 0x44, msg_id)

    def pack(self, timestamp_us: int, *values) -> bytes:
        """One whole DATA message of this topic."""
        return self.struct.pack(self.payload_size + 2, 0x44, self.msg_id, timestamp_us, *values)


class Batch:
    """Several topics packed together: one ``pack`` call makes one DATA message of each.

    ``pack(*args)`` takes, for each topic in order, its :attr:`Topic.header` ``(msg_size,
    'D', msg_id)``, then its timestamp and values; the topics must be bound.
    """

    def __init__(self, topics: Sequence[Topic]) -> None:
        self.topics = tuple(topics)
        self.struct = struct.Struct(_DATA_HEADER + "".join(_DATA_HEADER[1:] + t._codes for t in self.topics)[3:])
        self.pack = self.struct.pack


class UlogWriter:
    """Writes a ULog file into a binary stream.

    Call order: :meth:`start` (header, flag bits, information, formats, parameters), then
    any of :meth:`add_topic` (subscription), :meth:`write` (packed data), :meth:`log`,
    :meth:`parameter_changed`, :meth:`sync`. The stream is not flushed here.

    Parameters
    ----------
    stream : binary file
    """

    def __init__(self, stream: BinaryIO) -> None:
        self.stream = stream
        self.topics: dict[str, Topic] = {}
        self._started = False
        self._formats_written: set[str] = set()

    def start(self, timestamp_us: int, info: Iterable[tuple[str, object, str]] = (),
              topics: Iterable[Topic] = (), params: Iterable[tuple[str, float | int, bool, float | int]] = ()
              ) -> None:
        """Write the header and the definitions section.

        Parameters
        ----------
        timestamp_us : int
            Vehicle time (µs) at the start of the log.
        info : iterable of (key, value, type)
            INFORMATION messages (``type`` a ULog base type or ``"char[]"``).
        topics : iterable of Topic
            Formats to define (each subscribed later with :meth:`add_topic`).
        params : iterable of (name, value, is_int, default)
            Parameter values at the start and their declared defaults.
        """
        parts = [header_bytes(int(timestamp_us)), flag_bits_message()]
        parts += [info_message(k, v, t) for k, v, t in info]
        for topic in topics:
            if topic.name not in self._formats_written:
                self._formats_written.add(topic.name)
                parts.append(_message(b"F", topic.format_text.encode()))
        for name, value, is_int, default in params:
            parts.append(parameter_message(name, value, is_int))
            parts.append(parameter_default_message(name, default, is_int))
        self.stream.write(b"".join(parts))
        self._started = True

    def add_topic(self, topic: Topic, multi_id: int = 0) -> Topic:
        """Subscribe ``topic`` (its format given to :meth:`start`): give it the next message id."""
        if topic.name not in self._formats_written:
            raise UlogError(f"topic {topic.name} has no FORMAT in the definitions section")
        topic.bind(len(self.topics))
        self.topics[topic.name] = topic
        self.stream.write(add_logged_message(topic.msg_id, topic.name, multi_id))
        return topic

    def write(self, data: bytes) -> None:
        """Append packed DATA messages (from :meth:`Topic.pack`)."""
        self.stream.write(data)

    def log(self, level: int, timestamp_us: int, text: str) -> None:
        """A LOGGING message (one per line of ``text``)."""
        for line in text.splitlines() or [""]:
            self.stream.write(logging_message(level, int(timestamp_us), line[:1000]))

    def parameter_changed(self, name: str, value: float | int, is_int: bool) -> None:
        """A PARAMETER message in the data section: the value from here on."""
        self.stream.write(parameter_message(name, value, is_int))

    def sync(self) -> None:
        """A SYNC marker."""
        self.stream.write(sync_message())

    def dropout(self, duration_ms: int) -> None:
        """A DROPOUT message."""
        self.stream.write(dropout_message(duration_ms))
