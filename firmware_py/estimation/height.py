"""The height channel of the estimator: the height reference, its aiding, fallbacks and the ground.

Three sources measure the height: the barometer (relative: a turn-on offset and a slow
drift), GNSS (absolute, but with a time-correlated error of metres for a plain receiver,
centimetres with RTK) and an external pose (absolute, millimetres). As PX4's EKF2
(``EKF2_HGT_REF``) one of them is the **reference** (``EKF_HGT_REF``): it is fused as the
height itself, its offset pinned (not estimated). Another is **aiding**: fused with its own
offset estimated against the reference (the vertical filter's fourth state, ``OFFSET``), so
that its error does not move the height but it is ready to take over. The barometer is the
aiding source whenever it is not the reference; with the barometer as reference, the aiding
source is the pose if poses arrive, else GNSS (``EKF_GPS_HGT``).

Every source's model, in altitude (up) terms, is ``reading = home.alt - p + offset``;
``p`` is the NED down position. The reference is fused by :func:`kernel.fuse_v_pos` with
``z = home.alt - reading + pinned offset``, the aiding source by :func:`kernel.fuse_baro`
(written for the barometer, it is the model of any source with an estimated offset).

**Choice and fallback.** Before each height measurement the reference is chosen among the
sources available (a pose or GNSS height fused within ``EKF_POS_TOUT``, the barometer not
faulted): ``EKF_HGT_REF`` = 0 baro, then GNSS, then vision; 1 GNSS, then baro, then vision;
3 vision, then baro, then GNSS; -1 (auto, the default) vision, else GNSS with an RTK fix
(``fix_type`` >= 5: better than the barometer's drift), else baro, else GNSS. The barometer
is *faulted* after ``EKF_BARO_TOUT`` without an accepted sample (none, NaN or absurd
samples, or rejected innovations) and recovers after 1 s of accepted samples; the fault is
a health flag (:attr:`HeightChannel.baro_fault`). A change of reference keeps the height:
the new reference's offset is taken from its estimate (a fallback GNSS reference keeps the
bias estimated while it was aiding) -- except for an absolute source that is the first
choice (a pose, or RTK in auto), which is taken as it is (offset 0).

**The ground.** With the barometer as reference the estimator is told by the land detector
(:meth:`HeightChannel.set_on_ground`) whether the vehicle is on the ground; there the height
is held at the ground's (the ground's height and zero vertical speed are fused instead of the
barometer), the barometer's offset following its drift (time constant 1 s), as ArduPilot
recalibrates its barometer while disarmed. The ground is where the vehicle came to
rest (its estimate then); at power-up, before any height, the vehicle stands at the NED
origin's height (0 m), as PX4's local frame starts where the vehicle powers up. Height at
take-off and home (set at arming) are therefore the same, however long the vehicle waited.
In the air and without that knowledge the first GNSS or pose height initialises the height.

:class:`HeightChannel` is a mixin of :class:`~firmware_py.estimation.estimator.Estimator`; it
uses the delayed horizon's covariance ``_pv``, state views and helpers (``_interval``,
``_shift``) and the shared attributes (``_s``, ``counters``, ``params``, ``home``).
"""

from __future__ import annotations

import logging
import math

from firmware_py.estimation import kernel
from firmware_py.estimation.kernel import OFFSET

__all__ = ["AUTO", "BARO", "GNSS", "REFERENCE_NAMES", "VISION", "HeightChannel"]

log = logging.getLogger(__name__)

#: Height sources (the values of EKF_HGT_REF, as PX4's EKF2_HGT_REF), and auto.
BARO, GNSS, VISION, AUTO = 0, 1, 3, -1
REFERENCE_NAMES = {BARO: "baro", GNSS: "gnss", VISION: "vision", AUTO: "auto"}
_FALLBACKS = {BARO: (BARO, GNSS, VISION), GNSS: (GNSS, BARO, VISION), VISION: (VISION, BARO, GNSS)}
_INIT_VEL_SD = 2.0
#: Slot of each height source in Estimator.innovations (GNSS down, external vision down, barometer down).
_INNOVATION_SLOT = {"gps": 2, "pose": 5, "baro": 6}
_BARO_RECOVER_US = 1_000_000  # accepted barometer samples needed to clear a fault
_GROUND_TAU_S = 1.0  # the barometer offset's time constant on the ground
_GROUND_SPEED_M_S = 0.5  # no ground hold while the vertical speed estimate is larger (a fall)
_GROUND_SD_M = 0.01  # the ground's height as a measurement (the landing gear's compression is millimetres)
_GROUND_VEL_VAR = 0.02**2  # ... and no vertical motion, (m/s)^2


class HeightChannel:
    """The vertical measurements of :class:`~firmware_py.estimation.estimator.Estimator` (a mixin)."""

    # ------------------------------------------------------------------ parameters and state
    def _load_height_params(self, p: dict) -> None:
        self._hgt_request = p["EKF_HGT_REF"]
        self._gps_hgt = p["EKF_GPS_HGT"] != 0
        self._q_source = {BARO: p["EKF_BARO_DRIFT"] ** 2, GNSS: p["EKF_GPS_HB_DRIFT"] ** 2,
                          VISION: p["EKF_EV_HB_DRIFT"] ** 2}
        self._baro_tout_us = p["EKF_BARO_TOUT"] * 1e6
        if self._pv is not None:
            self._pv.set_noise(self._q_acc, self._q_bias, self._q_source[self._slot])

    def _reset_height(self) -> None:
        """The height part of :meth:`reset` (after the horizon's, which made the covariance)."""
        self._ref: int | None = None  # the active reference (None before the first height measurement)
        self._slot = BARO  # the source whose offset the state's OFFSET holds
        self._pv.set_noise(self._q_acc, self._q_bias, self._q_source[BARO])
        self._offset = 0.0
        self._offset_set = False
        self._pin = {BARO: 0.0, GNSS: 0.0, VISION: 0.0}  # the reference's pinned offset (m, reading - truth)
        self._pin_set = False  # (the barometer's; the absolute sources' default to 0)
        self._last_var = {BARO: self._baro_var, GNSS: 1.0, VISION: 1e-4}  # the last measurement variance
        self._gnss_us: int | None = None  # validity time of the last GNSS height
        self._pose_us: int | None = None  # ... pose height
        self._rtk = False
        self._baro_ok_us = 0  # ... last accepted barometer sample
        self._baro_fault = False
        self._baro_back_us: int | None = None  # first accepted sample after a fault
        self._aid_ok_us = 0  # last accepted aiding measurement
        self._ground_t_us: int | None = None
        self._last_baro_alt: float | None = None

    # ------------------------------------------------------------------ public
    def set_on_ground(self, on_ground: bool, rest_down_m: float = 0.0) -> None:
        """Whether the vehicle is on the ground (the land detector's verdict), for the barometer reference.

        Parameters
        ----------
        on_ground : bool
            True while landed: the height is then held at the ground's (where the vehicle
            came to rest).
        rest_down_m : float
            Before any height estimate: the frame centre's NED down position at rest at
            power-up (minus the landing gear's height above the NED origin's ground).
        """
        on_ground = bool(on_ground)
        if on_ground != self._on_ground:
            self._on_ground = on_ground
            self._ground_d = float(rest_down_m) if not self._v_init else None  # None: taken when at rest
            self._ground_t_us = None

    @property
    def height_reference(self) -> str:
        """The active height reference: ``"baro"``, ``"gnss"``, ``"vision"`` (``"none"`` before the first height)."""
        return REFERENCE_NAMES[self._ref] if self._ref is not None else "none"

    @property
    def baro_fault(self) -> bool:
        """True while the barometer is faulted (no accepted sample for EKF_BARO_TOUT)."""
        return self._baro_fault

    @property
    def _offset(self) -> float:
        """The aiding source's offset (m), from the state buffer."""
        return self._s[OFFSET]

    @_offset.setter
    def _offset(self, value: float) -> None:
        self._s[OFFSET] = value

    # ------------------------------------------------------------------ the reference
    def _choose_reference(self, t_m: int) -> tuple[int | None, bool]:
        """(reference, whether it is the first choice) among the sources available at ``t_m``."""
        tout = self._tout_us
        pose = self._pose_us is not None and t_m - self._pose_us <= tout
        gnss = self._gnss_us is not None and t_m - self._gnss_us <= tout
        baro = not self._baro_fault
        req = self._hgt_request
        if req == AUTO:
            if pose:
                return VISION, True
            if gnss and self._rtk:
                return GNSS, True
            if baro:
                return BARO, True
            if gnss and self._gps_hgt:
                return GNSS, False
            return self._ref, False
        available = {BARO: baro, GNSS: gnss and (self._gps_hgt or req == GNSS), VISION: pose}
        for i, source in enumerate(_FALLBACKS[req]):
            if available[source]:
                return source, i == 0
        return self._ref, False

    def _update_reference(self, t_m: int) -> None:
        """Judge the barometer, then choose the reference (and switch to it) before a height measurement."""
        if not self._baro_fault:
            if t_m - self._baro_ok_us > self._baro_tout_us:
                self._baro_fault = True
                self._baro_back_us = None
                self.counters["baro_faults"] += 1
                log.warning("estimator: barometer fault (no accepted sample for %.2f s)",
                            (t_m - self._baro_ok_us) * 1e-6)
        elif self._baro_back_us is not None and t_m - self._baro_back_us >= _BARO_RECOVER_US:
            self._baro_fault = False
            log.info("estimator: barometer recovered")
        ref, first_choice = self._choose_reference(t_m)
        if ref != self._ref and ref is not None:
            self._switch(ref, first_choice, t_m)

    def _switch(self, ref: int, first_choice: bool, t_m: int) -> None:
        """Make ``ref`` the reference; the height is kept (see the module's description)."""
        old = self._ref
        self._ref = ref
        if old is not None:
            log.warning("estimator: height reference %s -> %s", REFERENCE_NAMES[old], REFERENCE_NAMES[ref])
        held = self._slot == ref and self._offset_set and self._v_init  # its offset was being estimated
        if ref == BARO:
            self._pin[BARO] = self._offset if held else 0.0
            self._pin_set = held
        else:
            self._pin[ref] = self._offset if held and not first_choice else 0.0
        if ref != BARO:
            slot = BARO
        else:
            slot = VISION if self._pose_us is not None and t_m - self._pose_us <= self._tout_us else GNSS
        if slot != self._slot:
            self._set_slot(slot, old)

    def _set_slot(self, slot: int, old_ref: int | None) -> None:
        """Let the state's offset be ``slot``'s: the old reference's pinned offset if it is that source."""
        self._slot = slot
        pv = self._pv
        pv.set_noise(self._q_acc, self._q_bias, self._q_source[slot])
        if not self._v_init:
            self._offset_set = False
            return
        known = slot == old_ref and (slot != BARO or self._pin_set)
        self._offset = self._pin[slot] if known else 0.0
        self._offset_set = known
        if known:
            pv.reset_state(3, self._last_var[slot] + pv.variance(0))

    # ------------------------------------------------------------------ measurements
    def _fuse_gnss_height(self, d: float, sd: float, t_m: int, tau: float, ad: float, vd: float,
                          rtk: bool) -> None:
        """A GNSS height (NED down ``d``, SD ``sd``) with its vertical velocity ``vd``."""
        self._gnss_us = t_m
        self._rtk = rtk
        self._last_var[GNSS] = sd * sd
        self._update_reference(t_m)
        ref = self._ref
        if ref == GNSS:
            self._fuse_reference(GNSS, d + self._pin[GNSS], sd, t_m, tau, ad, self._gate2["gps"], vd, "gps")
        elif ref == BARO and not self._v_init and not self._on_ground:
            self._fuse_reference(GNSS, d, sd, t_m, tau, ad, self._gate2["gps"], vd, "gps")
        elif self._slot == GNSS and self._gps_hgt:
            self._fuse_aiding(self.home.alt_m - d, sd * sd, sd * sd, t_m, tau, ad, self._gate2["gps"], "gps")

    def _fuse_pose_height(self, pd: float, sd: float, t_m: int, tau: float, ad: float) -> None:
        """An external-pose height (NED down ``pd``, SD ``sd``)."""
        self._pose_us = t_m
        self._last_var[VISION] = sd * sd
        self._update_reference(t_m)
        ref = self._ref
        if ref == VISION:
            self._fuse_reference(VISION, pd + self._pin[VISION], sd, t_m, tau, ad, self._gate2["pose"], None, "pose")
        elif ref == BARO and not self._v_init and not self._on_ground:
            self._fuse_reference(VISION, pd, sd, t_m, tau, ad, self._gate2["pose"], None, "pose")
        elif self._slot == VISION:
            self._fuse_aiding(self.home.alt_m - pd, sd * sd, sd * sd, t_m, tau, ad, self._gate2["pose"], "pose")

    def _fuse_baro_sample(self, sample: tuple, t_m: int, tau: float, ad: float) -> None:
        """A barometer altitude (AMSL, the mean of ``n`` samples)."""
        alt, n = sample
        self._last_baro_alt = alt
        self._update_reference(t_m)
        if not self._v_init:
            if self._ref == BARO and self._on_ground:  # at power-up on the ground: the ground's height
                self._init_on_ground(alt, t_m)
            self._baro_accepted(t_m)
            return
        if self._ref == BARO:
            if self._on_ground and self._hold_ground(alt, t_m):
                # on the ground: the ground's height and no vertical motion are the measurements
                ok = self._fuse_reference(BARO, self._ground_d, _GROUND_SD_M, t_m, tau, ad, self._baro_gate2, None,
                                          "baro")
                self._fuse_v_vel(0.0, tau, ad, _GROUND_VEL_VAR)
            else:
                if not self._pin_set:  # a new barometer reference: the height kept
                    self._pin[BARO] = alt - (self.home.alt_m - self._xd[4])
                    self._pin_set = True
                sd = math.sqrt(self._baro_var / n)
                ok = self._fuse_reference(BARO, self.home.alt_m - alt + self._pin[BARO], sd, t_m, tau, ad,
                                          self._baro_gate2, None, "baro")
        elif self._slot == BARO:
            ok = self._fuse_aiding(alt, self._baro_var / n, self._baro_var, t_m, tau, ad, self._baro_gate2, "baro")
        else:
            return
        if ok:
            self._baro_accepted(t_m)
        else:
            self._baro_back_us = None

    def _baro_accepted(self, t_m: int) -> None:
        if t_m > self._baro_ok_us:
            self._baro_ok_us = t_m
        if self._baro_fault and self._baro_back_us is None:
            self._baro_back_us = t_m

    def _init_on_ground(self, alt: float, t_m: int) -> None:
        """The first height, on the ground at power-up: the ground's; the barometer's offset from it."""
        ground = self._ground_d if self._ground_d is not None else self._xd[4]
        pv = self._pv
        pv.reset_state(0, self._baro_var)
        pv.reset_state(1, _INIT_VEL_SD**2)
        self._shift(4, ground - self._xd[4], -self._xd[5])
        self._pin[BARO] = alt - (self.home.alt_m - ground)
        self._pin_set = True
        self._v_init = True
        self._last_v_ok_us = t_m
        self._ground_d = ground
        log.info("estimator: height initialised on the ground (%.2f m down)", ground)

    def _hold_ground(self, alt: float, t_m: int) -> bool:
        """On the ground: the barometer's offset follows its drift so that it reads the ground's height.

        Returns whether the height is held (not while the vertical speed estimate says it falls).
        """
        if abs(self._xd[5]) > _GROUND_SPEED_M_S:
            return False
        if self._ground_d is None:
            self._ground_d = self._xd[4]
            log.info("estimator: on the ground at %.2f m down: height held there", self._ground_d)
        target = alt - (self.home.alt_m - self._ground_d)
        last = self._ground_t_us
        self._ground_t_us = t_m
        if last is None or not self._pin_set:
            if not self._pin_set:
                self._pin[BARO] = target
                self._pin_set = True
            return True
        dt = min((t_m - last) * 1e-6, 1.0)
        self._pin[BARO] += dt / (_GROUND_TAU_S + dt) * (target - self._pin[BARO])
        return True

    def _fuse_reference(self, source: int, zd: float, sd: float, t_m: int, tau: float, ad: float, gate2: float,
                        vel: float | None, name: str) -> bool:
        """The reference height ``zd`` (NED down, offset applied); resets to it when rejected too long."""
        pv = self._pv
        r = kernel.v_pos_step(self._s, *pv.u, self._interval(pv), pv.q_acc, pv.q_bias, pv.q_offset, zd, sd, tau, ad,
                              gate2, 1.0 if self._v_init else 0.0, (self._last_us - self._td_us) * 1e-6)
        pv.u = r[:10]
        self.innovations[_INNOVATION_SLOT[name]] = r[11]
        if r[10]:
            self._last_v_ok_us = t_m
            return True
        y = r[11]
        if self._v_init:
            self.counters[name + "_gated"] += 1
            if t_m - self._last_v_ok_us <= self._rst_us:
                return False
        # first height, or rejected for EKF_RST_TOUT: reset to the measurement
        if self._v_init:
            self.counters["resets"] += 1
            log.warning("estimator: vertical position reset by %.2f m", y)
        xd = self._xd
        dv = 0.0
        if vel is not None:
            dv = vel - xd[5]
            pv.reset_state(1, self._gps_v_var)
        elif not self._v_init:
            pv.reset_state(1, _INIT_VEL_SD**2)
        pv.reset_state(0, sd * sd)
        self._shift(4, y - dv * tau, dv)
        self._v_init = True
        self._last_v_ok_us = t_m
        if self._ref == BARO and source != BARO:
            # the first height from an absolute source, with the barometer as reference: the barometer's
            # offset from it, and that source's (zero by construction) estimated from now on
            if self._last_baro_alt is not None:
                self._pin[BARO] = self._last_baro_alt - (self.home.alt_m - xd[4])
                self._pin_set = True
            if self._slot != source:
                self._slot = source
                pv.set_noise(self._q_acc, self._q_bias, self._q_source[source])
            self._offset = 0.0
            pv.reset_state(3, self._baro_var + sd * sd)
            self._offset_set = True
        elif self._slot == BARO and self._last_baro_alt is not None:
            self._offset = self._last_baro_alt - (self.home.alt_m - xd[4])
            pv.reset_state(3, self._baro_var + sd * sd)
            self._offset_set = True
        else:
            self._offset_set = False  # the aiding source's offset is taken from its next measurement
        return True

    def _fuse_aiding(self, alt: float, r: float, init_var: float, t_m: int, tau: float, ad: float, gate2: float,
                     name: str) -> bool:
        """The aiding source's altitude ``alt`` (AMSL) of variance ``r``; its offset is estimated."""
        if not self._v_init:
            return True
        pv = self._pv
        res = kernel.baro_step(self._s, *pv.u, self._interval(pv), pv.q_acc, pv.q_bias, pv.q_offset, alt,
                               self.home.alt_m, r, tau, ad, gate2, 1.0 if self._offset_set else 0.0,
                               (self._last_us - self._td_us) * 1e-6)
        pv.u = res[:10]
        self.innovations[_INNOVATION_SLOT[name]] = res[11]
        if not self._offset_set:
            self._offset += res[11]
            pv.reset_state(3, init_var + pv.variance(0))
            self._offset_set = True
            self._last_v_ok_us = max(self._last_v_ok_us, t_m)
            self._aid_ok_us = t_m
            return True
        if not res[10]:
            self.counters[name + "_gated"] += 1
            if t_m - self._aid_ok_us > self._rst_us:
                self._offset_set = False  # rejected for EKF_RST_TOUT: its offset is taken again
            return False
        self._aid_ok_us = t_m
        if t_m > self._last_v_ok_us:
            self._last_v_ok_us = t_m
        return True

    def _fuse_v_vel(self, zd: float, tau: float, ad: float, var: float | None = None) -> None:
        """A vertical velocity ``zd`` (GNSS, or zero on the ground) of variance ``var`` (default GNSS's)."""
        pv = self._pv
        r = kernel.v_vel_step(self._s, *pv.u, zd, self._gps_v_var if var is None else var, tau, ad,
                              self._gate2["gps"], (self._last_us - self._td_us) * 1e-6)
        pv.u = r[:10]
        if not r[10]:
            self.counters["gps_gated"] += 1
