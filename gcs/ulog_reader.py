"""Reading ULog files (PX4's, this autopilot's, the ground station's) into numpy arrays.

:func:`read_ulog` parses the whole file: the header, the formats, information, parameters
(at the start and their changes), logged strings and the data of every subscription, as
one structured array per topic (:meth:`UlogFile.topic` gives its fields as float or int
arrays, array fields as ``name[i]``). Damage is tolerated as PX4's tools tolerate it: a
partial last message (a killed process, a power cut) is dropped and :attr:`UlogFile.truncated`
says so; an unreadable message makes the reader look for the next SYNC marker (or give up
on the rest) and counts in :attr:`UlogFile.corrupt`. A file that is not ULog raises
:class:`UlogReadError`.
"""

from __future__ import annotations

import logging
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from firmware_py.interface.ulog import FILE_MAGIC, SYNC_MAGIC

__all__ = ["UlogFile", "UlogReadError", "read_ulog"]

log = logging.getLogger(__name__)

_DTYPES = {
    "int8_t": "i1", "uint8_t": "u1", "int16_t": "<i2", "uint16_t": "<u2", "int32_t": "<i4", "uint32_t": "<u4",
    "int64_t": "<i8", "uint64_t": "<u8", "float": "<f4", "double": "<f8", "bool": "?", "char": "S1",
}
_SCALAR = {k: struct.Struct("<" + c) for k, c in (("int8_t", "b"), ("uint8_t", "B"), ("int16_t", "h"),
                                                  ("uint16_t", "H"), ("int32_t", "i"), ("uint32_t", "I"),
                                                  ("int64_t", "q"), ("uint64_t", "Q"), ("float", "f"),
                                                  ("double", "d"), ("bool", "?"))}
_KNOWN = set(b"FIMPQABDLCSOR")


class UlogReadError(ValueError):
    """The file is not a ULog file (or holds nothing readable)."""


@dataclass
class UlogFile:
    """A parsed ULog file.

    Attributes
    ----------
    path : pathlib.Path
    start_us : int
        The header's timestamp (vehicle time, µs).
    info : dict
        INFORMATION values by key (INFORMATION_MULTIPLE values joined into lists).
    params : dict
        Parameter values of the definitions section.
    param_changes : list of (int, str, value)
        Parameter messages of the data section: (time µs of the last data before it, name, value).
    messages : list of (int, int, str)
        Logged strings: (level 0-7, time µs, text).
    formats : dict
        Field list ``[(type, name), ...]`` of each format.
    truncated : bool
        The file ends inside a message (dropped).
    corrupt : int
        Messages that could not be read (skipped to the next SYNC marker).
    """

    path: Path
    start_us: int
    info: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)
    param_changes: list = field(default_factory=list)
    messages: list = field(default_factory=list)
    formats: dict = field(default_factory=dict)
    truncated: bool = False
    corrupt: int = 0
    _data: dict = field(default_factory=dict, repr=False)

    @property
    def topics(self) -> list[str]:
        """Names of the topics with data (multi-instance topics as ``name`` for instance 0, else ``name.N``)."""
        return sorted(self._data)

    def has(self, name: str) -> bool:
        """True if ``name`` has data."""
        return name in self._data

    def topic(self, name: str) -> dict[str, np.ndarray]:
        """The fields of a topic as arrays (``timestamp`` in µs as int64; arrays as ``name[i]``).

        Raises
        ------
        KeyError
            If the file has no data of ``name``.
        """
        if name not in self._data:
            raise KeyError(f"{self.path.name} has no data of topic {name!r}")
        arr = self._data[name]
        out: dict[str, np.ndarray] = {}
        _flatten(arr, "", out)
        out["timestamp"] = out["timestamp"].astype(np.int64)
        return out


def _flatten(arr: np.ndarray, prefix: str, out: dict) -> None:
    for fname in arr.dtype.names:
        if fname.startswith("_padding"):
            continue
        col = arr[fname]
        if col.dtype.names:
            _flatten(col, f"{prefix}{fname}.", out)
        elif col.ndim > 1 and col.dtype.kind != "S":
            for i in range(col.shape[1]):
                out[f"{prefix}{fname}[{i}]"] = np.ascontiguousarray(col[:, i])
        else:
            out[prefix + fname] = np.ascontiguousarray(col)


def _parse_type(text: str) -> tuple[str, int]:
    base, _, rest = text.partition("[")
    return base, int(rest[:-1]) if rest else 0


def _dtype(name: str, formats: dict, cache: dict, depth: int = 0) -> np.dtype:
    if name in cache:
        return cache[name]
    if depth > 10:
        raise UlogReadError(f"format {name} nests too deep")
    fields = []
    for type_text, fname in formats[name]:
        base, count = _parse_type(type_text)
        if base == "char":
            dt = np.dtype(f"S{max(count, 1)}")
            count = 0
        elif base in _DTYPES:
            dt = np.dtype(_DTYPES[base])
        elif base in formats:
            dt = _dtype(base, formats, cache, depth + 1)
        else:
            raise UlogReadError(f"format {name}: unknown type {base}")
        fields.append((fname, dt, (count,)) if count else (fname, dt))
    cache[name] = dt_ = np.dtype(fields)
    return dt_


def _key_value(payload: bytes) -> tuple[str, object]:
    key_len = payload[0]
    type_text, _, key = payload[1:1 + key_len].decode("utf-8", "replace").partition(" ")
    raw = payload[1 + key_len:]
    base, count = _parse_type(type_text)
    if base == "char":
        return key, raw.decode("utf-8", "replace").rstrip("\0")
    scalar = _SCALAR.get(base)
    if scalar is not None and not count and len(raw) >= scalar.size:
        return key, scalar.unpack_from(raw)[0]
    return key, raw


def read_ulog(path: str | Path) -> UlogFile:
    """Parse a ULog file.

    Raises
    ------
    UlogReadError
        If it does not start with the ULog magic, or holds nothing after the header.
    OSError
        If it cannot be read.
    """
    path = Path(path)
    data = path.read_bytes()
    if len(data) < 16 or data[:7] != FILE_MAGIC:
        raise UlogReadError(f"{path} is not a ULog file (no ULog header)")
    result = UlogFile(path, struct.unpack_from("<Q", data, 8)[0])
    formats: dict[str, list] = {}
    subs: dict[int, tuple[str, int]] = {}
    chunks: dict[int, list] = {}
    last_t = result.start_us
    i, n = 16, len(data)
    in_data = False
    while i < n:
        if i + 3 > n:
            result.truncated = True
            break
        size, kind = data[i], data[i + 2]
        size |= data[i + 1] << 8
        end = i + 3 + size
        if kind not in _KNOWN or (kind == 0x44 and size < 2):
            result.corrupt += 1
            j = data.find(SYNC_MAGIC, i + 1)
            if j < 0:
                log.warning("%s: unreadable data at byte %d; the rest of the file is skipped", path, i)
                break
            i = j + len(SYNC_MAGIC)
            continue
        if end > n:
            result.truncated = True
            break
        payload = data[i + 3:end]
        i = end
        if kind == 0x44:  # D
            msg_id = payload[0] | payload[1] << 8
            if msg_id in chunks:
                chunks[msg_id].append(payload[2:])
                if len(payload) >= 10:
                    last_t = struct.unpack_from("<Q", payload, 2)[0]
            continue
        try:
            if kind == 0x46:  # F
                name, _, body = payload.decode("utf-8", "replace").partition(":")
                formats[name] = [tuple(f.strip().split(" ", 1)) for f in body.split(";") if f.strip()]
            elif kind == 0x41:  # A
                multi_id, msg_id = payload[0], payload[1] | payload[2] << 8
                subs[msg_id] = (payload[3:].decode("utf-8", "replace"), multi_id)
                chunks[msg_id] = []
                in_data = True
            elif kind == 0x49:  # I
                key, value = _key_value(payload)
                result.info[key] = value
            elif kind == 0x4D:  # M
                key, value = _key_value(payload[1:])
                values = result.info.setdefault(key, [])
                if isinstance(values, list):
                    if payload[0] and values and isinstance(values[-1], str) and isinstance(value, str):
                        values[-1] += value
                    else:
                        values.append(value)
            elif kind == 0x50:  # P
                key, value = _key_value(payload)
                if in_data:
                    result.param_changes.append((last_t, key, value))
                else:
                    result.params[key] = value
            elif kind == 0x4C:  # L
                t = struct.unpack_from("<Q", payload, 1)[0]
                result.messages.append((payload[0] - 0x30 if payload[0] >= 0x30 else payload[0], t,
                                        payload[9:].decode("utf-8", "replace")))
            elif kind == 0x43:  # C (tagged logging)
                t = struct.unpack_from("<Q", payload, 3)[0]
                result.messages.append((payload[0] - 0x30 if payload[0] >= 0x30 else payload[0], t,
                                        payload[11:].decode("utf-8", "replace")))
            elif kind == 0x52:  # R
                in_data = True
        except (struct.error, IndexError, ValueError):
            result.corrupt += 1
    if not formats and not subs:
        raise UlogReadError(f"{path} holds no ULog definitions (empty or cut after the header)")
    cache: dict = {}
    for msg_id, (name, multi_id) in subs.items():
        parts = chunks.get(msg_id)
        if not parts or name not in formats:
            continue
        try:
            dt = _dtype(name, formats, cache)
        except UlogReadError as exc:
            log.warning("%s: topic %s skipped: %s", path, name, exc)
            continue
        size = dt.itemsize
        last = dt.names[-1]
        slack = dt[last].itemsize if last.startswith("_padding") else 0  # PX4 drops a trailing padding
        good = [p if len(p) == size else p + bytes(size - len(p)) for p in parts if size - slack <= len(p) <= size]
        if len(good) != len(parts):
            result.corrupt += len(parts) - len(good)
        if not good:
            continue
        key = name if multi_id == 0 else f"{name}.{multi_id}"
        result._data[key] = np.frombuffer(b"".join(good), dtype=dt)
    result.formats = formats
    if result.truncated:
        log.info("%s ends inside a message (a cut-off log); the partial message is dropped", path)
    return result
