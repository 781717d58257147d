"""SET_POSITION_TARGET_LOCAL_NED to a Commander offboard set-point, honouring type_mask.

Per axis, a set position is tracked as given; a velocity without a position is
integrated from the previous set-point (at MAVSDK's 20 Hz the reference position moves
in 5 cm steps at 1 m/s); an axis with neither holds where it was. Ignored velocities and
accelerations are zero feed-forward; yaw is held, set, or integrated from the yaw rate
the same way. The commander falls back to hold when set-points stop for COM_OF_LOSS_T
(vehicle time).

Frames: MAV_FRAME_LOCAL_NED (1); MAV_FRAME_LOCAL_OFFSET_NED (7, position relative to the
vehicle); MAV_FRAME_BODY_NED (8, velocity and acceleration in the yaw-rotated body axes);
MAV_FRAME_BODY_OFFSET_NED (9, both relative to the vehicle, yaw-rotated).
"""

from __future__ import annotations

import math

from firmware_py.navigation.trajectory import TrajectoryPoint

from .dialect import mavlink

__all__ = ["OffboardInput", "SetpointError"]

_IGNORE_POS = (1, 2, 4)
_IGNORE_VEL = (8, 16, 32)
_IGNORE_ACC = (64, 128, 256)
_FORCE = 512
_IGNORE_YAW = 1024
_IGNORE_YAW_RATE = 2048
_FRAMES = (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_OFFSET_NED, mavlink.MAV_FRAME_BODY_NED,
           mavlink.MAV_FRAME_BODY_OFFSET_NED)


class SetpointError(ValueError):
    """A set-point that cannot be flown (unsupported frame or mask, non-finite values)."""


class OffboardInput:
    """Turns set-point messages into trajectory points (keeps what integration needs)."""

    def __init__(self) -> None:
        self._last: TrajectoryPoint | None = None
        self._last_time_s: float | None = None

    def reset(self) -> None:
        """Forget the previous set-point."""
        self._last = None
        self._last_time_s = None

    def convert(self, msg, time_s: float, est, max_gap_s: float) -> TrajectoryPoint:
        """The trajectory point of one SET_POSITION_TARGET_LOCAL_NED.

        Parameters
        ----------
        msg : MAVLink_set_position_target_local_ned_message
        time_s : float
            Vehicle time now.
        est : EstimatorState
            The current estimate (for the vehicle-relative frames and the hold values).
        max_gap_s : float
            Integration never spans more than this (the set-point timeout).

        Raises
        ------
        SetpointError
        """
        mask = int(msg.type_mask)
        frame = int(msg.coordinate_frame)
        if frame not in _FRAMES:
            raise SetpointError(f"coordinate frame {frame} not supported")
        if mask & _FORCE:
            raise SetpointError("force set-points are not supported")
        yaw_now = est.euler_rad[2]
        prev = self._last
        gap = 0.0
        if prev is not None:
            gap = time_s - self._last_time_s
            if not 0.0 <= gap <= max_gap_s:  # a stale set-point: start again from the vehicle
                prev, gap = None, 0.0
        pos_in = (msg.x, msg.y, msg.z)
        vel_in = (msg.vx, msg.vy, msg.vz)
        acc_in = (msg.afx, msg.afy, msg.afz)
        body = frame in (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED)
        offset = frame in (mavlink.MAV_FRAME_LOCAL_OFFSET_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED)
        c, s = math.cos(yaw_now), math.sin(yaw_now)

        def rotate(v):
            return (c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]) if body else tuple(v)

        def given(values, bits, what):
            out = []
            for value, bit in zip(values, bits):
                if mask & bit:
                    out.append(None)
                elif not math.isfinite(value):
                    raise SetpointError(f"{what} is not finite but not masked out")
                else:
                    out.append(float(value))
            return out

        pos = given(pos_in, _IGNORE_POS, "position")
        vel = given(vel_in, _IGNORE_VEL, "velocity")
        acc = given(acc_in, _IGNORE_ACC, "acceleration")
        if offset and any(v is not None for v in pos):
            rel = rotate([v or 0.0 for v in pos]) if frame == mavlink.MAV_FRAME_BODY_OFFSET_NED else pos
            pos = [None if pos[i] is None else est.position_ned_m[i] + rel[i] for i in range(3)]
        if body and any(v is not None for v in vel):
            rv = rotate([v or 0.0 for v in vel])
            vel = [None if vel[i] is None else rv[i] for i in range(3)]
        if body and any(v is not None for v in acc):
            ra = rotate([v or 0.0 for v in acc])
            acc = [None if acc[i] is None else ra[i] for i in range(3)]

        position = []
        for i in range(3):
            if pos[i] is not None:
                position.append(pos[i])
            elif prev is not None:
                position.append(prev.position[i] + prev.velocity[i] * gap)
            else:
                position.append(est.position_ned_m[i])
        velocity = tuple(0.0 if v is None else v for v in vel)
        acceleration = tuple(0.0 if a is None else a for a in acc)
        yaw_rate = 0.0 if mask & _IGNORE_YAW_RATE or not math.isfinite(msg.yaw_rate) else float(msg.yaw_rate)
        if not mask & _IGNORE_YAW:
            if not math.isfinite(msg.yaw):
                raise SetpointError("yaw is not finite but not masked out")
            yaw = float(msg.yaw)
        elif prev is not None:
            yaw = math.remainder(prev.yaw + prev.yaw_rate * gap, 2.0 * math.pi)
        else:
            yaw = yaw_now
        point = TrajectoryPoint(tuple(position), velocity, acceleration, yaw=yaw, yaw_rate=yaw_rate)
        self._last = point
        self._last_time_s = time_s
        return point
