"""The delayed position horizon of the estimator: measurement queue, delayed filter, fusions.

Per NED axis a linear Kalman filter on ``(p, v, b)``, ``b`` an acceleration bias in NED,
with the barometer offset as a fourth vertical state; north and east share one covariance
(same model, same measurement instants, jointly gated). The filter runs on a delayed
horizon, now minus the largest delay seen (at most ``EKF_DELAY_MAX``): the IMU steps are
buffered and the measurements queued by time of validity, and both are fused in time order
when the horizon reaches them, each measurement at its exact instant inside an IMU step (the
measurement row carries the sub-step time). Every correction ``dx`` made at the horizon is
carried to the output state at the current time as ``F(T) dx`` (exact: the error dynamics
are linear and input independent), inside the fusion kernels. A fix's delay is
``frame.time_us - fix.time_us``; a fix stamped with its arrival time gets
``EKF_GPS_DELAY``/``EKF_EV_DELAY``. Innovations are gated; a state whose measurements stay
rejected for ``EKF_RST_TOUT`` is reset to them.

:class:`DelayedHorizon` is a mixin of :class:`~firmware_py.estimation.estimator.Estimator`:
it keeps its own state (made by :meth:`~DelayedHorizon._reset_horizon`) in the estimator's
attributes and uses the shared ones, the kernel state buffer ``_s``, ``counters``,
``params``, ``home``, ``_mode``, ``_last_us`` and the attitude aiding's
``_pose_attitude``/``_tilt_from_bias``.
"""

from __future__ import annotations

import heapq
import logging
import math
from array import array
from collections import deque

from firmware_py.estimation import kernel
from firmware_py.estimation.kalman import Cov3, Cov4
from firmware_py.estimation.kernel import B, XD, XO
from firmware_py.estimation.limits import ALT_MAX_M, ALT_MIN_M, POS_LIMIT, POS_MIN, VEL_LIMIT, ok3
from firmware_py.interface.geodesy import geodetic_to_ned
from firmware_py.interface.messages import GpsFix, PoseFix

__all__ = ["DelayedHorizon"]

log = logging.getLogger(__name__)

_AVG_SPAN_US = 50_000  # samples further apart than this are not averaged together
_INIT_POS_VAR = 100.0
_INIT_VEL_SD = 2.0
_INIT_BIAS_SD = 0.3
_INIT_OFFSET_SD = 0.5


class DelayedHorizon:
    """The position filter of :class:`~firmware_py.estimation.estimator.Estimator` (a mixin)."""

    def _load_horizon_params(self, p: dict) -> None:
        us = 1e6
        self._q_acc = p["EKF_ACC_NOISE"] ** 2
        self._q_bias = p["EKF_ABIAS_NOISE"] ** 2
        self._delay_max_us = round(p["EKF_DELAY_MAX"] * us)
        self._gps_delay_us = round(p["EKF_GPS_DELAY"] * us)
        self._ev_delay_us = round(p["EKF_EV_DELAY"] * us)
        self._gate2 = {"gps": p["EKF_GPS_GATE"] ** 2, "pose": p["EKF_EV_GATE"] ** 2}
        self._baro_gate2 = p["EKF_BARO_GATE"] ** 2
        self._gps_v_var = p["EKF_GPS_V_NOISE"] ** 2
        self._baro_var = p["EKF_BARO_NOISE"] ** 2
        self._ev_avg = p["EKF_EV_AVG"]
        self._ev_p_min = p["EKF_EV_P_MIN"]
        self._baro_avg = p["EKF_BARO_AVG"]
        if self._ph is not None:
            self._ph.set_noise(self._q_acc, self._q_bias)

    def _reset_horizon(self, ini) -> float:
        """The position part of :meth:`reset`, from ``ini`` (an EstimatorState or None); returns the position
        variance."""
        s = self._s
        # position: delayed state, output state, shared biases and offset
        if ini is not None:
            pn, pe, pd = ini.position_ned_m
            vn, ve, vd = ini.velocity_ned_m_s
        else:
            pn = pe = pd = vn = ve = vd = 0.0
        s[XD:XD + 6] = s[XO:XO + 6] = array("d", (pn, vn, pe, ve, pd, vd))
        view = memoryview(s)
        self._xd = view[XD:XD + 6]  # the delayed and output states and the NED acceleration bias, in the buffer
        self._xo = view[XO:XO + 6]
        self._b = view[B:B + 3]
        self._td_us = 0
        pos_var = 0.25 if ini is not None else _INIT_POS_VAR
        vel_var = 0.25 if ini is not None else _INIT_VEL_SD**2
        self._ph = Cov3((pos_var, vel_var, _INIT_BIAS_SD**2))
        self._pv = Cov4((pos_var, vel_var, _INIT_BIAS_SD**2, _INIT_OFFSET_SD**2))
        self._ph.set_noise(self._q_acc, self._q_bias)
        self._h_init = ini is not None
        self._v_init = ini is not None
        self._inputs: deque[tuple] = deque()
        self._moved = (0.0, 0.0)  # cumulative horizontal NED bias moved into the tilt
        self._meas: list[tuple] = []
        self._pose_acc: list | None = None
        self._baro_acc: list | None = None
        self._seq = 0
        self._delay_us = 0
        self._last_h_ok_us = 0  # validity time of the last accepted horizontal position
        self._last_v_ok_us = 0  # ... vertical position or barometer
        self._last_aid_us: int | None = None  # ... horizontal position or velocity (tilt aiding)
        self._gnss_floor = 0.0
        return pos_var

    def _pose(self, pose: PoseFix, t_us: int) -> None:
        c = self.counters
        self._pose_seen = True
        try:
            pn, pe, pd = pose.position_ned_m
            w, x, y, z = pose.quaternion_wxyz
            n2 = w * w + x * x + y * y + z * z
            sd = pose.position_std_m
            ok = (
                POS_MIN < pn < POS_LIMIT and POS_MIN < pe < POS_LIMIT and POS_MIN < pd < POS_LIMIT
                and 0.25 < n2 < 4.0 and -2.0 < w < 2.0 and -2.0 < x < 2.0 and -2.0 < y < 2.0 and -2.0 < z < 2.0
            )
            stamp = pose.time_us
        except (TypeError, ValueError, AttributeError):
            ok = False
        if not ok:
            c["pose_invalid"] += 1
            return
        t_m = self._validity(stamp, t_us, self._ev_delay_us)
        if t_m is None:
            c["pose_stale"] += 1
            return
        self._pose_attitude(w, x, y, z, t_m, t_us)
        if not (isinstance(sd, (int, float)) and 0.0 <= sd < 1e3):
            sd = 0.0
        floor = self._ev_p_min
        if floor > sd:
            sd = floor
        acc = self._pose_acc
        if acc is not None and t_m - acc[0] > _AVG_SPAN_US:
            self._flush_pose()
            acc = None
        if acc is None:
            self._pose_acc = acc = [t_m, t_m, 1, pn, pe, pd, sd]
        else:
            acc[1] += t_m
            acc[2] += 1
            acc[3] += pn
            acc[4] += pe
            acc[5] += pd
            if sd > acc[6]:
                acc[6] = sd
        if acc[2] >= self._ev_avg:
            self._flush_pose()

    def _flush_pose(self) -> None:
        """Queue the average of the accumulated pose positions (one fusion per EKF_EV_AVG fixes)."""
        _, t_sum, n, sn, se, sd_sum, sd = self._pose_acc
        self._pose_acc = None
        self._push(round(t_sum / n), "pose", (sn / n, se / n, sd_sum / n, sd / math.sqrt(n)))

    def _validity(self, stamp: object, t_us: int, default_delay_us: int) -> int | None:
        """Time of validity of a fix: its stamp if earlier than the frame, else the default delay."""
        if not isinstance(stamp, int) or stamp >= t_us:
            stamp = t_us - default_delay_us
        delay = t_us - stamp
        if delay > self._delay_max_us:
            return None
        if delay > self._delay_us:
            self._delay_us = delay
        return stamp

    def _push(self, t_m: int, kind: str, payload: tuple) -> None:
        self._seq += 1
        heapq.heappush(self._meas, (t_m, self._seq, kind, payload))

    def _queue_gps(self, fix: GpsFix, t_us: int) -> None:
        c = self.counters
        try:
            ok = (
                -90.0 <= fix.lat_deg <= 90.0 and -180.0 <= fix.lon_deg <= 180.0
                and ALT_MIN_M < fix.alt_m < ALT_MAX_M and ok3(fix.vel_ned_m_s, VEL_LIMIT) and fix.fix_type >= 3
            )
            if ok:
                n, e, d = geodetic_to_ned(self.home, fix.lat_deg, fix.lon_deg, fix.alt_m)
                ok = POS_MIN < n < POS_LIMIT and POS_MIN < e < POS_LIMIT
                eph = fix.eph_m if 0.0 <= fix.eph_m < 1e4 else 1e4
                epv = fix.epv_m if 0.0 <= fix.epv_m < 1e4 else 1e4
                stamp = fix.time_us
        except (TypeError, ValueError, AttributeError):
            ok = False
        if not ok:
            c["gps_invalid"] += 1
            return
        if self._mode == 2 and not self.params["EKF_GPS_WITH_EV"]:
            return
        t_m = self._validity(stamp, t_us, self._gps_delay_us)
        if t_m is None:
            c["gps_stale"] += 1
            return
        floor = self.params["EKF_GPS_P_MIN"]
        vn, ve, vd = fix.vel_ned_m_s
        self._push(t_m, "gps", (n, e, d, vn, ve, vd, max(eph, floor), max(epv, floor), fix.fix_type >= 5))

    def _queue_baro(self, alt: object, t_us: int) -> None:
        """Queue barometer samples, EKF_BARO_AVG at a time averaged into one fusion."""
        if not (isinstance(alt, float) and ALT_MIN_M < alt < ALT_MAX_M):
            self.counters["baro_invalid"] += 1
            return
        acc = self._baro_acc
        if acc is not None and t_us - acc[0] > _AVG_SPAN_US:
            self._flush_baro()
            acc = None
        if acc is None:
            self._baro_acc = acc = [t_us, t_us, 1, alt]
        else:
            acc[1] += t_us
            acc[2] += 1
            acc[3] += alt
        if acc[2] >= self._baro_avg:
            self._flush_baro()

    def _flush_baro(self) -> None:
        _, t_sum, n, alt_sum = self._baro_acc
        self._baro_acc = None
        self._seq += 1
        heapq.heappush(self._meas, (round(t_sum / n), self._seq, "baro", (alt_sum / n, n)))

    def _run_delayed(self, t_us: int) -> None:
        """Advance the delayed filter to the fusion horizon, fusing measurements in time order."""
        horizon = t_us - self._delay_us
        inputs = self._inputs
        meas = self._meas
        s = self._s
        while True:
            # the buffered steps up to the horizon or to the next measurement's step, in one call
            t1 = kernel.advance(s, inputs, horizon, meas[0][0] if meas else None, self._moved)
            if t1 is not None:
                self._td_us = t1
            if not (inputs and inputs[0][1] <= horizon and meas and meas[0][0] < inputs[0][1]):
                break
            # measurements inside the next step: fused at its start, with its input
            t0, t1, dt, an, ae, ad, moved = inputs[0]
            self._td_us = t0
            while meas and meas[0][0] < t1:
                t_m, _, kind, payload = heapq.heappop(meas)
                mn, me = self._moved
                self._fuse(kind, payload, t_m, t0, an - (mn - moved[0]), ae - (me - moved[1]), ad, t_us)
        t1 = self._td_us
        while meas and meas[0][0] <= t1:
            t_m, _, kind, payload = heapq.heappop(meas)
            self._fuse(kind, payload, t_m, t1, 0.0, 0.0, 0.0, t_us)

    def _fuse(self, kind: str, payload: object, t_m: int, t0: int, an: float, ae: float, ad: float,
              t_us: int) -> None:
        tau = (t_m - t0) * 1e-6
        if tau < 0.0:
            if tau < -0.002:
                self.counters["late"] += 1
            an = ae = ad = 0.0
        if kind == "baro":
            self._fuse_baro_sample(payload, t_m, tau, ad)
            return
        if kind == "gps":
            n, e, d, vn, ve, vd, sd_h, sd_v, rtk = payload
            self._fuse_h_pos(n, e, sd_h, t_m, tau, an, ae, "gps", (vn, ve))
            self._fuse_gnss_height(d, sd_v, t_m, tau, ad, vd, rtk)
            self._fuse_h_vel(vn, ve, t_m, tau, an, ae)
            self._fuse_v_vel(vd, tau, ad)
        else:
            n, e, d, sd = payload
            self._fuse_h_pos(n, e, sd, t_m, tau, an, ae, "pose", None)
            self._fuse_pose_height(d, sd, t_m, tau, ad)
        self._tilt_from_bias(t_us)

    def _interval(self, cov: Cov3 | Cov4) -> float:
        """The covariance's propagation interval to the delayed state (s); its time moves there if later."""
        td = self._td_us
        d = (td - cov.time_us) * 1e-6
        if d > 0.0:
            cov.time_us = td
        return d

    def _shift(self, i: int, dp: float, dv: float) -> None:
        """Reset-type change of position/velocity (state index ``i``), delayed and output alike."""
        big_t = (self._last_us - self._td_us) * 1e-6
        self._xd[i] += dp
        self._xd[i + 1] += dv
        self._xo[i] += dp + dv * big_t
        self._xo[i + 1] += dv

    def _fuse_h_pos(self, zn: float, ze: float, sd: float, t_m: int, tau: float, an: float, ae: float,
                    source: str, vel: tuple | None) -> None:
        ph = self._ph
        r = kernel.h_pos_step(self._s, *ph.u, self._interval(ph), ph.q_acc, ph.q_bias, zn, ze, sd, tau, an, ae,
                              self._gate2[source], 1.0 if self._h_init else 0.0, (self._last_us - self._td_us) * 1e-6)
        ph.u = r[:6]
        k = 0 if source == "gps" else 3
        self.innovations[k] = r[7]
        self.innovations[k + 1] = r[8]
        if not r[6]:
            yn = r[7]
            ye = r[8]
            if not self._h_init:
                self._reset_h(yn, ye, sd, vel, tau)
                self._last_h_ok_us = t_m
                return
            self.counters[source + "_gated"] += 1
            if t_m - self._last_h_ok_us > self._rst_us:
                self._reset_h(yn, ye, sd, vel, tau)
                self._last_h_ok_us = t_m
            return
        self._last_h_ok_us = t_m
        self._gnss_floor = sd if source == "gps" else 0.0
        if self._last_aid_us is None or t_m > self._last_aid_us:
            self._last_aid_us = t_m

    def _reset_h(self, yn: float, ye: float, sd: float, vel: tuple | None, tau: float) -> None:
        if self._h_init:
            self.counters["resets"] += 1
            log.warning("estimator: horizontal position reset by (%.2f, %.2f) m", yn, ye)
        ph = self._ph
        dvn = dve = 0.0
        if vel is not None:
            dvn = vel[0] - self._xd[1]
            dve = vel[1] - self._xd[3]
            ph.reset_state(1, self._gps_v_var)
        elif not self._h_init:
            ph.reset_state(1, _INIT_VEL_SD**2)
        ph.reset_state(0, sd * sd)
        self._shift(0, yn - dvn * tau, dvn)
        self._shift(2, ye - dve * tau, dve)
        self._h_init = True

    def _fuse_h_vel(self, zn: float, ze: float, t_m: int, tau: float, an: float, ae: float) -> None:
        ph = self._ph
        r = kernel.h_vel_step(self._s, *ph.u, zn, ze, self._gps_v_var, tau, an, ae, self._gate2["gps"],
                              (self._last_us - self._td_us) * 1e-6)
        ph.u = r[:6]
        if not r[6]:
            self.counters["gps_gated"] += 1
            return
        if self._last_aid_us is None or t_m > self._last_aid_us:
            self._last_aid_us = t_m
