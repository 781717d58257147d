"""Waits in vehicle time, in the style of ArduPilot's autotest.

Every timeout of :class:`Waits` counts seconds of the vehicle's clock (``time_boot_ms``),
so a test means the same at any speed-up; the link is watched meanwhile (a vehicle that
stops talking, or whose clock stops, raises :class:`~gcs.connection.errors.VehicleLost`
after ``stall_timeout_s`` of wall clock).
"""

from __future__ import annotations

import time
from typing import Any, Callable

from firmware_py.mavlink.dialect import mavlink

from .errors import FlightAborted, WaitTimeout
from .session import Session
from .state import MODES, VehicleState

__all__ = ["Waits"]


class Waits(Session):
    """The waits of a session (:meth:`wait_until` and the named conditions built on it)."""

    def wait_until(self, predicate: Callable[[VehicleState], Any], timeout_s: float, what: str = "condition",
                   on_timeout: Callable[[VehicleState], str] | None = None,
                   abort: Callable[[VehicleState], str | None] | None = None, abort_grace_s: float = 0.5) -> Any:
        """Wait until ``predicate(state)`` is truthy; return its value.

        Parameters
        ----------
        predicate : callable
            Called with :attr:`state` under the session's lock: keep it short.
        timeout_s : float
            Vehicle-time limit (seconds of ``time_boot_ms``) from the call.
        what : str
            For the error message.
        on_timeout : callable, optional
            Extra detail for the timeout message, from the state.
        abort : callable, optional
            Returns a reason to give up (e.g. the vehicle left the mission), else None; the
            wait gives up once the reason has held for ``abort_grace_s`` of vehicle time (so
            that messages reporting one event in a different order do not trip it).
        abort_grace_s : float

        Raises
        ------
        WaitTimeout
            If the vehicle clock passes the limit first.
        FlightAborted
            If ``abort`` gives a reason.
        VehicleLost
            If the vehicle stops (see :class:`gcs.connection.Connection`); also after
            ``stall_timeout_s`` without the vehicle clock advancing.
        """
        next_tick = 0.0
        abort_since: float | None = None
        with self._cond:
            start = self.state.time_s
            while True:
                value = predicate(self.state)
                if value:
                    return value
                if abort is not None:
                    reason = abort(self.state)
                    t = self.state.time_s if self.state.time_s is not None else 0.0
                    if not reason:
                        abort_since = None
                    elif abort_since is None:
                        abort_since = t
                    elif t - abort_since >= abort_grace_s:
                        raise FlightAborted(f"{what}: {reason} (t = {t:.2f} s)")
                self._raise_pending(clock=True)
                now_t = self.state.time_s
                if start is None:
                    start = now_t
                if now_t is not None and start is not None and now_t - start > timeout_s:
                    detail = on_timeout(self.state) if on_timeout is not None else ""
                    raise WaitTimeout(f"{what}: not within {timeout_s:g} s of vehicle time "
                                      f"(t = {now_t:.2f} s{'; ' + detail if detail else ''})")
                if self.on_tick is not None and time.monotonic() >= next_tick:
                    next_tick = time.monotonic() + 0.1
                    self.on_tick(self.state)
                self._cond.wait(0.1)

    def wait_time(self, t_s: float, timeout_s: float | None = None) -> float:
        """Wait until the vehicle clock reaches ``t_s``; return it."""
        limit = timeout_s if timeout_s is not None else max(0.0, t_s - (self.state.time_s or 0.0)) + 5.0
        return self.wait_until(lambda s: s.time_s is not None and s.time_s >= t_s and s.time_s, limit,
                               f"vehicle time {t_s:g} s")

    def wait_for(self, seconds: float) -> float:
        """Let ``seconds`` of vehicle time pass."""
        with self._cond:
            now = self.state.time_s or 0.0
        return self.wait_time(now + seconds, seconds + 5.0)

    def wait_heartbeat(self, timeout_s: float = 5.0) -> None:
        """Wait for the next autopilot heartbeat (vehicle time)."""
        count = self.state.heartbeats
        self.wait_until(lambda s: s.heartbeats > count, timeout_s, "heartbeat")

    def wait_ready(self, timeout_s: float = 30.0) -> None:
        """Wait until home is set and the pre-arm checks pass (SYS_STATUS PREARM_CHECK)."""
        self.wait_until(lambda s: s.home_ned_m is not None and s.prearm_ok, timeout_s, "ready to arm",
                        lambda s: f"home {'set' if s.home_ned_m else 'not set'}, pre-arm "
                                  f"{'ok' if s.prearm_ok else 'failing'}")

    def wait_mode(self, mode: str, timeout_s: float = 10.0) -> None:
        """Wait for ``mode`` (a key of :data:`~gcs.connection.MODES`) in the heartbeat."""
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r}; known: {', '.join(MODES)}")
        self.wait_until(lambda s: s.mode == mode, timeout_s, f"mode {mode}", lambda s: f"mode {s.mode}")

    def wait_armed(self, timeout_s: float = 5.0) -> None:
        """Wait until the heartbeat says armed."""
        self.wait_until(lambda s: s.armed, timeout_s, "armed")

    def wait_disarmed(self, timeout_s: float = 30.0) -> None:
        """Wait until the heartbeat says disarmed."""
        self.wait_until(lambda s: s.heartbeats and not s.armed, timeout_s, "disarmed", lambda s: f"mode {s.mode}")

    def wait_landed(self, timeout_s: float = 60.0) -> None:
        """Wait until EXTENDED_SYS_STATE reports the vehicle on the ground."""
        self.wait_until(lambda s: s.landed, timeout_s, "landed",
                        lambda s: f"landed state {s.landed_state}, altitude {s.relative_alt_m}")

    def wait_altitude(self, altitude_m: float, tolerance_m: float = 0.1, timeout_s: float = 30.0,
                      hold_s: float = 0.0) -> float:
        """Wait until the altitude above home is within ``tolerance_m`` of ``altitude_m``.

        Parameters
        ----------
        altitude_m, tolerance_m : float
            Target and tolerance (GLOBAL_POSITION_INT.relative_alt, the estimate).
        timeout_s : float
            Vehicle-time limit.
        hold_s : float
            It must stay within the tolerance this long (vehicle time).

        Returns
        -------
        float
            The altitude reached.
        """
        since: list[float] = []

        def inside(s: VehicleState):
            alt = s.relative_alt_m
            if alt is None or abs(alt - altitude_m) > tolerance_m:
                since.clear()
                return None
            if not since:
                since.append(s.time_s or 0.0)
            return (s.time_s or 0.0) - since[0] >= hold_s and alt

        return self.wait_until(inside, timeout_s, f"altitude {altitude_m:g} ± {tolerance_m:g} m",
                               lambda s: f"altitude {s.relative_alt_m}")

    def left_mission(self, state: VehicleState) -> str | None:
        """Why the vehicle is no longer flying its mission (mode and the latest warning), else None."""
        if state.mode in ("mission", None) and state.armed:
            return None
        if state.reached and state.mission_total and max(state.reached) >= state.mission_total - 1:
            return None
        warnings = [text for _, severity, text in state.texts[-10:] if severity <= mavlink.MAV_SEVERITY_WARNING]
        why = f"; last warning: {warnings[-1]}" if warnings else ""
        return f"the vehicle left the mission (mode {state.mode}, {'armed' if state.armed else 'disarmed'}){why}"

    def wait_mission_item(self, seq: int, timeout_s: float = 60.0, in_mission: bool = True) -> float:
        """Wait for MISSION_ITEM_REACHED of item ``seq``; return the vehicle time it came.

        With ``in_mission``, give up (:class:`~gcs.connection.errors.FlightAborted`) as soon as
        the vehicle leaves the mission (a failsafe, another ground station).
        """
        return self.wait_until(lambda s: s.reached.get(seq), timeout_s, f"mission item {seq} reached",
                               lambda s: f"current item {s.mission_seq}, mode {s.mode}",
                               abort=self.left_mission if in_mission else None)

    def wait_mission_current(self, seq: int, timeout_s: float = 30.0, in_mission: bool = True) -> float:
        """Wait until MISSION_CURRENT reports item ``seq`` (or a later one) as current; return the
        vehicle time item ``seq`` became current."""
        return self.wait_until(lambda s: s.seq_started.get(seq) if s.mission_seq is not None and s.mission_seq >= seq
                               else None, timeout_s, f"mission item {seq} current",
                               lambda s: f"current item {s.mission_seq}",
                               abort=self.left_mission if in_mission else None)

    def wait_mission_complete(self, timeout_s: float = 60.0) -> None:
        """Wait for MISSION_CURRENT's mission_state COMPLETE."""
        self.wait_until(lambda s: s.mission_state == mavlink.MISSION_STATE_COMPLETE, timeout_s, "mission complete",
                        lambda s: f"current item {s.mission_seq}, mode {s.mode}")
