"""Messages of every type of the dialect with random fields (for codec tests)."""

from __future__ import annotations

import math
import random

from firmware_py.mavlink.dialect import mavlink

__all__ = ["packable_classes", "random_message"]

_INT_RANGES = {"int8_t": (-128, 127), "uint8_t": (0, 255), "int16_t": (-32768, 32767), "uint16_t": (0, 65535),
               "int32_t": (-2**31, 2**31 - 1), "uint32_t": (0, 2**32 - 1), "int64_t": (-2**63, 2**63 - 1),
               "uint64_t": (0, 2**64 - 1), "uint8_t_mavlink_version": (0, 255)}


def _value(rng: random.Random, ftype: str, zero: bool):
    if ftype == "char":
        return b""
    if ftype in ("float", "double"):
        return 0.0 if zero else rng.choice([rng.uniform(-1e3, 1e3), 1.5, -0.0, math.inf])
    lo, hi = _INT_RANGES[ftype]
    return 0 if zero else rng.randint(lo, hi)


def random_message(cls, rng: random.Random, zero_tail: bool = False):
    """A message of class ``cls`` with random fields (trailing zeros when ``zero_tail``: MAVLink 2 trims them)."""
    args = []
    names = cls.fieldnames
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))  # array_lengths go in wire order
    for k, (name, ftype) in enumerate(zip(names, cls.fieldtypes)):
        length = lengths[name]
        zero = zero_tail and k >= len(names) // 2
        if ftype == "char":
            text = "" if zero else "".join(rng.choice("abcXYZ019 ") for _ in range(rng.randint(0, max(1, length))))
            args.append(text.encode()[:max(1, length)])
        elif length:
            args.append([_value(rng, ftype, zero) for _ in range(length)])
        else:
            args.append(_value(rng, ftype, zero))
    return cls(*args)


def packable_classes() -> list:
    """The message classes of the dialect that pack with random fields, by id."""
    out = []
    mav = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    for _, cls in sorted(mavlink.mavlink_map.items()):
        try:
            random_message(cls, random.Random(0)).pack(mav)
        except Exception:
            continue
        out.append(cls)
    return out
