"""A user's client flight on a SITL's API link: ``python bench/client_flight.py --port 14540``.

The client of the lockstep-with-a-client benchmark (``bench/client.py``), run as a process of
its own as a user's script would be: it connects to the autopilot's API link, waits until the
vehicle is ready to arm, arms, takes off, hovers ``--hover`` seconds of vehicle time, lands
and waits for the disarm, **reading every message the link sends** (the default streams and
the forwarded ground truth) and counting them by type. Three clients fly the same sequence:

* ``pymavlink``: ``mavutil.mavlink_connection("udpin:...")`` and ``recv_match`` on every
  message, as the pymavlink examples do (the figure of issue 18);
* ``mavsdk``: MAVSDK-Python (its C++ core parses the link; the script awaits the telemetry
  it needs, as a MAVSDK user does);
* ``gcs``: the project's own client, :class:`gcs.connection.Connection` (a reader thread,
  waits in vehicle time).

At the end one JSON object goes to ``--json`` (or stdout): the vehicle time and wall time of
the flight from the arm command to the disarm (its real-time factor), the messages per type
(pymavlink and gcs), the frames pymavlink found missing by their sequence numbers (a client
that cannot keep up loses datagrams in its socket's buffer), the client's CPU time, and whether every phase completed. The timeouts
are vehicle time; a wall-clock guard (``--wall-guard``) ends a stuck client with an error.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

#: PX4's encoding of AUTO.LOITER (hold), the mode a take-off ends in.
_HOLD_CUSTOM_MODE = (4 << 16) | (3 << 24)


class ClientError(RuntimeError):
    """The flight did not complete (the message says where)."""


def _cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


class _Guard:
    """A wall-clock limit for the whole flight (a stuck SITL must not hang a benchmark or a test)."""

    def __init__(self, limit_s: float) -> None:
        self.end = time.monotonic() + limit_s

    def check(self, what: str) -> None:
        if time.monotonic() > self.end:
            raise ClientError(f"wall-clock guard expired while {what}")


# ---------------------------------------------------------------------------------- pymavlink
def fly_pymavlink(port: int, altitude_m: float, hover_s: float, guard: _Guard) -> dict:
    """The flight with a pymavlink ``mavutil`` connection, every message read with ``recv_match``."""
    from pymavlink import mavutil

    mav = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=245, source_component=190,
                                     dialect="common")
    m = mavutil.mavlink
    counts: dict[str, int] = {}
    state = {"t": None, "alt": None, "armed": False, "mode": None, "prearm": False, "landed": None, "target": None}
    acks: dict[int, int] = {}
    next_heartbeat = [0.0]

    def pump(what: str) -> None:
        """Read one message (blocking up to 0.1 s), keep the state, heartbeat at 1 Hz wall clock."""
        guard.check(what)
        now = time.monotonic()
        if now >= next_heartbeat[0] and state["target"] is not None:
            next_heartbeat[0] = now + 1.0
            mav.mav.heartbeat_send(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, m.MAV_STATE_ACTIVE)
        msg = mav.recv_match(blocking=True, timeout=0.1)
        if msg is None:
            return
        kind = msg.get_type()
        if kind == "BAD_DATA":
            counts[kind] = counts.get(kind, 0) + 1
            return
        counts[kind] = counts.get(kind, 0) + 1
        if state["target"] is None:
            if kind == "HEARTBEAT" and msg.get_srcComponent() == 1 and msg.type != m.MAV_TYPE_GCS:
                state["target"] = msg.get_srcSystem()
            return
        if msg.get_srcSystem() != state["target"]:
            return
        ms = getattr(msg, "time_boot_ms", None)
        if ms is not None and (state["t"] is None or ms * 1e-3 > state["t"]):
            state["t"] = ms * 1e-3
        if kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
            state["armed"] = bool(msg.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED)
            state["mode"] = msg.custom_mode
        elif kind == "GLOBAL_POSITION_INT":
            state["alt"] = msg.relative_alt * 1e-3
        elif kind == "SYS_STATUS":
            state["prearm"] = bool(msg.onboard_control_sensors_health & m.MAV_SYS_STATUS_PREARM_CHECK)
        elif kind == "EXTENDED_SYS_STATE":
            state["landed"] = msg.landed_state
        elif kind == "COMMAND_ACK":
            acks[msg.command] = msg.result

    def wait(predicate, timeout_s: float, what: str) -> None:
        """Pump until ``predicate()``; a timeout in vehicle time (checked after the predicate: a
        client that could not keep up may have lost datagrams, and its clock then jumps)."""
        start = state["t"]
        while not predicate():
            pump(what)
            if start is None:
                start = state["t"]
            elif state["t"] is not None and state["t"] - start > timeout_s and not predicate():
                raise ClientError(f"{what}: not within {timeout_s:g} s of vehicle time (t = {state['t']:.2f} s)")

    def command(cmd: int, *params: float, what: str) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        for attempt in range(5):
            acks.pop(cmd, None)
            mav.mav.command_long_send(state["target"], 1, cmd, attempt, *p)
            end = time.monotonic() + 1.0
            while cmd not in acks and time.monotonic() < end:
                pump(what)
            if acks.get(cmd) == m.MAV_RESULT_ACCEPTED:
                return
            if cmd in acks and acks[cmd] != m.MAV_RESULT_TEMPORARILY_REJECTED:
                raise ClientError(f"{what}: refused (MAV_RESULT {acks[cmd]})")
        raise ClientError(f"{what}: no accepting COMMAND_ACK")

    try:
        wait(lambda: state["target"] is not None, math.inf, "waiting for the autopilot's heartbeat")
        wait(lambda: state["prearm"], 60.0, "waiting for the pre-arm checks")
        t0, wall0, cpu0, counted0, lost0 = state["t"], time.perf_counter(), _cpu_s(), dict(counts), mav.mav_loss
        command(m.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, what="arming")
        command(m.MAV_CMD_NAV_TAKEOFF, 0.0, 0.0, 0.0, math.nan, math.nan, math.nan, altitude_m, what="take-off")
        wait(lambda: state["mode"] == _HOLD_CUSTOM_MODE and state["alt"] is not None
             and abs(state["alt"] - altitude_m) < 0.2, 60.0, "taking off")
        hover_end = state["t"] + hover_s
        wait(lambda: state["t"] >= hover_end, hover_s + 5.0, "hovering")
        command(m.MAV_CMD_NAV_LAND, 0.0, 0.0, 0.0, math.nan, math.nan, math.nan, math.nan, what="landing")
        wait(lambda: not state["armed"], 60.0, "landing")
        wall, cpu = time.perf_counter() - wall0, _cpu_s() - cpu0
        flown = {k: v - counted0.get(k, 0) for k, v in counts.items() if v - counted0.get(k, 0)}
        return {"vehicle_s": state["t"] - t0, "wall_s": wall, "cpu_s": cpu, "messages": flown,
                "lost": mav.mav_loss - lost0, "_perf_end": wall0 + wall}
    finally:
        mav.close()


# ---------------------------------------------------------------------------------- gcs.connection
def fly_gcs(port: int, altitude_m: float, hover_s: float, guard: _Guard) -> dict:
    """The flight with the project's client (:class:`gcs.connection.Connection`)."""
    from gcs.connection import Connection

    with Connection(f"udpin:127.0.0.1:{port}", stall_timeout_s=10.0) as conn:
        conn.connect(timeout_s=max(1.0, guard.end - time.monotonic()))
        conn.on_tick = lambda _state: guard.check("flying")
        conn.wait_ready(60.0)
        t0, wall0, cpu0, messages0 = conn.state.time_s, time.perf_counter(), _cpu_s(), conn.state.messages
        conn.arm()
        conn.takeoff(altitude_m)
        conn.wait_until(lambda s: s.mode == "hold" and s.relative_alt_m is not None
                        and abs(s.relative_alt_m - altitude_m) < 0.2, 60.0, "take-off")
        conn.wait_for(hover_s)
        conn.land()
        conn.wait_disarmed(60.0)
        end = time.perf_counter()
        return {"vehicle_s": conn.state.time_s - t0, "wall_s": end - wall0, "cpu_s": _cpu_s() - cpu0,
                "messages": {"all": conn.state.messages - messages0}, "_perf_end": end}


# ---------------------------------------------------------------------------------- MAVSDK
def fly_mavsdk(port: int, altitude_m: float, hover_s: float, guard: _Guard) -> dict:
    """The flight with MAVSDK-Python (telemetry subscriptions; the C++ core parses every message)."""
    import asyncio

    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    async def flight() -> dict:
        system = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            await system.add_any_connection(f"udpin://127.0.0.1:{port}")
            drone = await system.first_autopilot(timeout_s=max(1.0, guard.end - time.monotonic()))
            if drone is None:
                raise ClientError("MAVSDK found no autopilot")
            tel, act = TelemetryAsync(drone), ActionAsync(drone)

            async def until(probe, what: str):
                while True:
                    guard.check(what)
                    value = await probe()
                    if value:
                        return value
                    await asyncio.sleep(0.005)

            async def vehicle_s() -> float:
                return (await tel.attitude_euler()).timestamp_us * 1e-6

            async def ready():
                h = await tel.health()
                return h.is_armable and h.is_home_position_ok

            await until(ready, "waiting for the pre-arm checks")
            t0, wall0, cpu0 = await vehicle_s(), time.perf_counter(), _cpu_s()
            await act.set_takeoff_altitude(altitude_m)
            await act.arm()
            await act.takeoff()

            async def hovering():
                mode = int(await tel.flight_mode())
                alt = (await tel.position()).relative_altitude_m
                return mode == 3 and abs(alt - altitude_m) < 0.2

            await until(hovering, "taking off")
            hover_end = await vehicle_s() + hover_s

            async def hovered():
                return await vehicle_s() >= hover_end

            await until(hovered, "hovering")
            await act.land()

            async def disarmed():
                return not await tel.armed()

            await until(disarmed, "landing")
            end = time.perf_counter()
            return {"vehicle_s": await vehicle_s() - t0, "wall_s": end - wall0, "cpu_s": _cpu_s() - cpu0,
                    "messages": {}, "_perf_end": end}
        finally:
            system.destroy()

    return asyncio.run(flight())


CLIENTS = {"pymavlink": fly_pymavlink, "gcs": fly_gcs, "mavsdk": fly_mavsdk}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--client", choices=sorted(CLIENTS), default="pymavlink")
    parser.add_argument("--port", type=int, default=14540, help="the API link's UDP port (udpin)")
    parser.add_argument("--altitude", type=float, default=2.0, help="take-off altitude above home, m")
    parser.add_argument("--hover", type=float, default=30.0, help="hover time, s of vehicle time")
    parser.add_argument("--wall-guard", type=float, default=300.0, help="give up after this many wall seconds")
    parser.add_argument("--json", help="write the result here (default: stdout)")
    args = parser.parse_args(argv)
    cpu_start = _cpu_s()
    result: dict = {"client": args.client, "pid": os.getpid()}
    try:
        result.update(CLIENTS[args.client](args.port, args.altitude, args.hover, _Guard(args.wall_guard)))
        result["wall_start"] = time.time() - (time.perf_counter() - result.pop("_perf_end")) - result["wall_s"]
        result["ok"] = True
        result["rtf"] = result["vehicle_s"] / result["wall_s"]
    except Exception as exc:  # reported in the result: the benchmark shows why a run failed
        result.update(ok=False, error=f"{type(exc).__name__}: {exc}")
    result["cpu_total_s"] = _cpu_s() - cpu_start
    text = json.dumps(result, indent=1, sort_keys=True)
    if args.json:
        Path(args.json).write_text(text, encoding="utf-8")
    else:
        print(text)
    return 0 if result["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
