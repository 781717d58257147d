"""A simulated flight battery, drained by the power the rotors draw.

The vehicle model has no battery, so the autopilot estimates one from what it measures:
the rotor speeds (ESC telemetry) give the shaft power ``d Omega^3`` of each rotor (``d``
the nominal drag-torque coefficient), divided by the motor and ESC efficiency and added to
the avionics draw. The pack is ``BAT1_N_CELLS`` cells whose open-circuit voltage falls
linearly with the charge drawn from ``BAT1_V_CHARGED`` to ``BAT1_V_EMPTY`` per cell, behind
an internal resistance; the current solves ``P = (V_oc - R I) I``. ``SIM_BAT_DRAIN``
multiplies the charge drawn (tests drain a pack in seconds). The state of charge feeds
BATTERY_STATUS and the commander's low- and critical-battery failsafes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

from firmware_py.params import ParamDef

__all__ = ["PARAMS", "REPORT_US", "UPDATE_US", "BatteryMonitor", "BatteryState", "SimulatedBattery"]

_G = "Battery"

PARAMS: tuple[ParamDef, ...] = (
    ParamDef("BAT1_N_CELLS", 4, 1, 14, "", "Number of cells in series", kind="int", group=_G),
    ParamDef("BAT1_CAPACITY", 5000.0, 100.0, 100000.0, "mAh", "Capacity of the pack", group=_G),
    ParamDef("BAT1_V_CHARGED", 4.2, 3.0, 4.5, "V", "Open-circuit cell voltage when full", group=_G),
    ParamDef("BAT1_V_EMPTY", 3.5, 2.5, 4.0, "V", "Open-circuit cell voltage when empty", group=_G),
    ParamDef("BAT1_R_INTERNAL", 0.02, 0.0, 1.0, "Ohm", "Internal resistance of the pack", group=_G),
    ParamDef("SIM_BAT_EFF", 0.7, 0.1, 1.0, "", "Motor and ESC efficiency (shaft power / electrical power)",
             group=_G),
    ParamDef("SIM_BAT_AVIONICS", 5.0, 0.0, 100.0, "W", "Power drawn by the avionics", group=_G),
    ParamDef("SIM_BAT_DRAIN", 1.0, 0.0, 1000.0, "", "Multiplier of the charge drawn (0: the pack never drains)",
             group=_G),
)

_DEFAULTS = {p.name: p.default for p in PARAMS}
#: Vehicle time between two updates of the estimate, and between two reports to the commander (µs):
#: the failsafes' rate (a pack's charge changes over minutes).
UPDATE_US, REPORT_US = 100_000, 100_000


@dataclass(frozen=True)
class BatteryState:
    """The battery at one instant (SI units, charge in mAh).

    Attributes
    ----------
    voltage_v : float
        Terminal voltage of the pack.
    cell_voltage_v : float
        ``voltage_v / cells``.
    cells : int
    current_a : float
    power_w : float
        Electrical power drawn.
    consumed_mah, consumed_wh : float
        Charge and energy drawn since the start.
    remaining : float
        State of charge in [0, 1].
    time_remaining_s : float
        At the present current (inf while no current flows).
    """

    voltage_v: float
    cell_voltage_v: float
    cells: int
    current_a: float
    power_w: float
    consumed_mah: float
    consumed_wh: float
    remaining: float
    time_remaining_s: float


class SimulatedBattery:
    """Integrates the rotor power into a state of charge.

    Parameters
    ----------
    params : mapping
        Parameter values (a ParamStore); the ``BAT1_*``/``SIM_BAT_*`` declarations here are
        used for any name the mapping lacks.
    drag_torque_coeff_n_m_s2 : float
        Nominal ``d`` of one rotor (reaction torque ``d Omega^2``).
    """

    def __init__(self, params: Mapping, drag_torque_coeff_n_m_s2: float) -> None:
        self.params = params
        self.drag = float(drag_torque_coeff_n_m_s2)
        self.consumed_mah = 0.0
        self.consumed_wh = 0.0
        self._last_time_s: float | None = None
        # Values read so far; kept only for a store that reports its changes.
        self._values: dict[str, float] | None = None
        self._pack_values: tuple | None = None
        subscribe = getattr(params, "subscribe", None)
        if callable(subscribe):
            self._values = {}
            subscribe(self._forget)
        self._now = self._evaluate(0.0)
        self._state: BatteryState | None = None

    def _p(self, name: str) -> float:
        values = self._values
        if values is not None and name in values:
            return values[name]
        value = float(self.params[name]) if name in self.params else float(_DEFAULTS[name])
        if values is not None:
            values[name] = value
        return value

    def _forget(self, name: str, value: float) -> None:
        """A parameter changed: drop every cached value."""
        self._values.clear()
        self._pack_values = None

    def _pack(self) -> tuple:
        """The pack's parameters (cached while the store reports no change)."""
        cached = self._pack_values
        if cached is None:
            cached = (int(self._p("BAT1_N_CELLS")), self._p("BAT1_CAPACITY"), self._p("BAT1_V_CHARGED"),
                      self._p("BAT1_V_EMPTY"), self._p("BAT1_R_INTERNAL"), self._p("SIM_BAT_EFF"),
                      self._p("SIM_BAT_AVIONICS"))
            if self._values is not None:
                self._pack_values = cached
        return cached

    def _evaluate(self, shaft_power_w: float) -> tuple[float, float, float, float]:
        """(terminal voltage, current, remaining, time left) at ``shaft_power_w`` now."""
        cells, capacity, v_full, v_empty, resistance, efficiency, avionics = self._pack()
        remaining = min(max(1.0 - self.consumed_mah / capacity, 0.0), 1.0)
        v_oc = cells * (v_empty + (v_full - v_empty) * remaining)
        power = shaft_power_w / efficiency + avionics
        if resistance > 0.0:
            disc = v_oc * v_oc - 4.0 * resistance * power
            # Beyond the pack's maximum power the current saturates at V_oc / 2R.
            current = (v_oc - math.sqrt(max(disc, 0.0))) / (2.0 * resistance)
        else:
            current = power / v_oc
        voltage = v_oc - resistance * current
        left_mah = remaining * capacity
        time_left = math.inf if current <= 0.0 else left_mah * 3.6 / current
        return voltage, current, remaining, time_left

    @property
    def state(self) -> BatteryState:
        """The battery after the last :meth:`update` (built when read)."""
        state = self._state
        if state is None:
            voltage, current, remaining, time_left = self._now
            cells = self._pack()[0]
            state = self._state = BatteryState(voltage, voltage / cells, cells, current, voltage * current,
                                               self.consumed_mah, self.consumed_wh, remaining, time_left)
        return state

    @property
    def remaining(self) -> float:
        """State of charge in [0, 1] after the last :meth:`update`."""
        return self._now[2]

    def update(self, time_s: float, rotor_speed_rad_s: Sequence[float], running: bool = True) -> None:
        """Advance to vehicle time ``time_s`` with the rotors at ``rotor_speed_rad_s``.

        Parameters
        ----------
        time_s : float
            Vehicle time; a step backwards restarts the integration without drawing.
        rotor_speed_rad_s : sequence of float
            Measured rotor speeds.
        running : bool
            False when the motors are unpowered (disarmed): only the avionics draw.
        """
        shaft = 0.0
        if running:
            drag = self.drag
            for w in rotor_speed_rad_s:
                if -math.inf < w < math.inf:
                    shaft += drag * abs(w) ** 3
        now = self._evaluate(shaft)
        last = self._last_time_s
        self._last_time_s = time_s
        if last is not None and time_s > last:
            dt = time_s - last
            drain = self._p("SIM_BAT_DRAIN")
            voltage, current = now[0], now[1]
            self.consumed_mah += current * dt / 3.6 * drain
            self.consumed_wh += voltage * current * dt / 3600.0 * drain
            now = self._evaluate(shaft)
        self._now = now
        self._state = None


class BatteryMonitor:
    """The battery estimate on its schedule: updated every :data:`UPDATE_US` of vehicle time, its
    state of charge reported every :data:`REPORT_US` (the commander's low- and critical-battery
    failsafes). The ground-station service and a scenario flight run the same one, so that a run's
    battery failsafes do not depend on whether a ground station is attached.

    Parameters
    ----------
    autopilot : Autopilot
        Its parameters and airframe give the pack; the reports go to its commander, through its
        failure injection (``failures``, the battery faults) when it has one.

    Attributes
    ----------
    battery : SimulatedBattery
    next_us : int
        Vehicle time of the next update: call :meth:`step` once the estimate reaches it.
    """

    def __init__(self, autopilot) -> None:
        af = autopilot.airframe
        self.battery = SimulatedBattery(autopilot.params, af.drag_torque_coeff_n_m_s2 * af.rotor_efficiency)
        self._commander = autopilot.commander
        self._failures = getattr(autopilot, "failures", None)
        self.next_us = 0
        self._next_report_us = 0

    def step(self, t_us: int, rotor_speed_rad_s: Sequence[float], running: bool) -> None:
        """Update the estimate at vehicle time ``t_us`` (µs), and report if a report is due."""
        self.next_us = t_us + UPDATE_US
        self.battery.update(t_us * 1e-6, rotor_speed_rad_s, running=running)
        if t_us >= self._next_report_us:
            self._next_report_us = t_us + REPORT_US
            if self._failures is not None:
                self._failures.battery_report(self._commander, self.battery.remaining)
            else:
                self._commander.report_battery(self.battery.remaining)
