"""Bit-exact comparison shared by the tests of compiled and interpreted code paths."""

import dataclasses
import struct


def bits(value):
    """``value`` with every float replaced by its bit pattern (NaN == NaN, 0.0 != -0.0).

    Tuples, lists and dataclasses are compared field by field; anything else as it is.
    """
    if isinstance(value, float):
        return struct.pack("<d", value)
    if isinstance(value, (tuple, list)):
        return tuple(bits(v) for v in value)
    if dataclasses.is_dataclass(value):
        return type(value).__name__, tuple(bits(getattr(value, f.name)) for f in dataclasses.fields(value))
    return value
