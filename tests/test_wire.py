"""The sim link's float32 quantisation (firmware_py.interface.wire): compiled == interpreted, edge values, bad input."""

from __future__ import annotations

import dataclasses
import math
from array import array

import pytest
from support.bits import bits as _bits

from firmware_py.codegen import plain_slotted
from firmware_py.codegen.bindings import record_fields
from firmware_py.interface import wire
from firmware_py.interface.messages import ActuatorCommand, GpsFix, SensorFrame

native = pytest.mark.skipif(wire.NATIVE is None, reason="firmware_py.interface._wire_native is not built here")

_EDGE_VALUES = (0.0, -0.0, 1e-46, -1e-46, 1e-310, 3.4028235e38, 3.4028236e38, 3.5e38, -1e39, 1e300, math.inf,
                -math.inf, math.nan, 0.1, -7.25, 101325.0, 1e45)


def _wire_cases():
    """Frames and commands whose float fields take every edge value (and ordinary ones)."""
    import random

    rng = random.Random(5)
    for k in range(400):
        v = [rng.choice(_EDGE_VALUES) if rng.random() < 0.5 else rng.uniform(-1e3, 1e3) for _ in range(20)]
        frame = SensorFrame(k, tuple(v[0:3]), tuple(v[3:6]), tuple(v[6:9]), v[9], v[10], v[11], (v[12], v[13]),
                            (v[14], v[15]), rng.choice((True, False, 0, 1)), rng.choice((True, False, 0, 1)))
        command = ActuatorCommand((v[16], v[17]), (v[18], v[19]), rng.choice((True, False, 0, 1)))
        yield frame, command
    # ints where floats are expected, as the interpreted code takes them
    yield (SensorFrame(1, (0, 1, 2), (3, 4, 5), (6, 7, 8), 101325, 10, 20, (0, 0), (150, 150), True, False),
           ActuatorCommand((150, 151), (0, 0), True))


@native
def test_compiled_wire_rounding_equals_the_interpreted_one():
    """The float32 rounding survives the C compiler (GCC 12's vectoriser once dropped it) on every edge value."""
    fix = GpsFix(5, 35.0, 51.0, 1200.0, (0.1, 0.2, 0.3), 0.5, 0.8, 3, 12)
    n = 0
    for frame, command in _wire_cases():
        compiled = wire.NATIVE.wire_frame(frame, fix, None)
        assert _bits(compiled) == _bits(wire.wire_frame_python(frame, fix, None))
        assert compiled.gps is fix and type(compiled.mag_updated) is bool
        for rmax, travel in ((300.0, 0.06), (1e-300, 1e300), (7, 1)):
            assert (_bits(wire.NATIVE.wire_command(command, rmax, travel))
                    == _bits(wire.wire_command_python(command, rmax, travel)))
        n += 1
    assert n == 401
    rounded = wire.wire_frame_python(next(_wire_cases())[0], None, None)
    assert rounded.accel_frd_m_s2 == tuple(array("f", next(_wire_cases())[0].accel_frd_m_s2))


def test_wire_functions_refuse_malformed_records():
    functions = [wire.wire_frame_python] + ([wire.NATIVE.wire_frame] if wire.NATIVE else [])
    good = next(_wire_cases())[0]
    for wire_frame in functions:
        with pytest.raises((TypeError, ValueError)):
            wire_frame(dataclasses.replace(good, accel_frd_m_s2=(1.0, 2.0)), None, None)
        with pytest.raises(TypeError):
            wire_frame(dataclasses.replace(good, baro_altitude_m="high"), None, None)
    commands = [wire.wire_command_python] + ([wire.NATIVE.wire_command]
                                                       if wire.NATIVE else [])
    for wire_command in commands:
        with pytest.raises((TypeError, ValueError)):
            wire_command(ActuatorCommand((1.0,), (0.0, 0.0)), 300.0, 0.06)
        with pytest.raises(TypeError):
            wire_command(ActuatorCommand((1.0, None), (0.0, 0.0)), 300.0, 0.06)




@native
def test_compiled_records_equal_the_class_built_ones():
    """wire_frame()/wire_command() fill the slots themselves; calling the classes instead gives the same."""
    cases = list(_wire_cases())[:50]

    def run():
        return [repr((wire.wire_frame(f, None, None), wire.wire_command_of(c, 300.0, 0.06))) for f, c in cases]

    direct = run()
    try:
        assert wire.NATIVE.bind(SensorFrame, False, ActuatorCommand, False) == (False, False)
        called = run()
    finally:
        assert wire.NATIVE.bind(SensorFrame, True, ActuatorCommand, True) == (True, True)
    assert called == direct


def test_frame_and_command_qualify_for_direct_construction():
    assert plain_slotted(SensorFrame, record_fields(SensorFrame))
    assert plain_slotted(ActuatorCommand, record_fields(ActuatorCommand))
