"""Strapdown mechanisation in the local-level NED frame, one IMU sample at a time.

State: geodetic position (lat, lon rad; ellipsoidal h m), velocity v_eb_n (m/s), attitude
q_nb (unit quaternion, scalar first). The step from t_{k-1} to t_k (Groves 2nd ed. sec. 5.5,
Savage, *Strapdown Analytics* ch. 7):

1. body rotation vector phi and specific-force velocity increment dv_b over the interval,
   both in the body frame at t_{k-1}, with coning and sculling terms;
2. attitude ``q_nb(k) = q(-omega_in_n T) * q_nb(k-1) * q(phi)`` (exact rotation-vector update);
3. velocity ``v(k) = v(k-1) + C_nb(k-1) dv_b - T/2 omega_in_n x (C_nb dv_b)
   + (g_n - (2 omega_ie_n + omega_en_n) x v_mid) T`` with v_mid predicted at mid-interval;
4. position by the trapezoidal rule on the curvilinear equations (Groves eq. 5.56).

Inputs are either sampled rates (sample k is the instantaneous omega_ib_b, f_ib_b at t_k;
the step uses samples k-1 and k, taking both as linear in time over the interval:
``phi = (w0+w1)T/2 + T^2/12 w0 x w1`` and the exact integral of the linear model for the
sculling term) or increments (dtheta, dv over (t_{k-1}, t_k]; two-sample coning
``phi = dtheta + dtheta_prev x dtheta / 12`` and sculling
``dv + dtheta x dv / 2 + (dtheta_prev x dv + dv_prev x dtheta) / 12``, Savage eqs. 7.1.1-7.2).
The third-order term ``dtheta x (dtheta x dv) / 6`` is left out, as in the usual two-sample
algorithms; at 200 Hz and 1 rad/s it is below 2e-8 m/s per step.

Vertical channel (:class:`VerticalMode`): ``free`` integrates it (unstable with time constant
sqrt(R/2g), about 570 s); ``hold`` keeps h and v_d at their values; ``aided`` closes a
critically damped second-order loop on an external ellipsoidal height (a barometer referred
to the WGS-84 ellipsoid), with time constant ``aiding_time_constant``.

:class:`Strapdown` is the per-sample path: its step, :func:`mechanise`, is a pure function in
scalar float code (per-operation numpy costs about 1 us a call), compiled by numba where it is
installed (:func:`mechanise_kernel`; :mod:`companion.kernels`: the same floats bit for bit);
:func:`nav_step_reference` with :func:`coning_sculling` and :func:`increments_from_rates` is the
plain vectorised reference it is tested against.
"""

import dataclasses
import enum
import functools
import math
import operator

import numpy as np

from companion import earth, frames, kernels
from companion.reasons import Reason


class VerticalMode(enum.StrEnum):
    FREE = "free"
    HOLD = "hold"
    AIDED = "aided"


@dataclasses.dataclass(frozen=True, slots=True)
class ImuLimits:
    """Sample validation limits.

    gyro_range, accel_range: per-axis full scale (rad/s, m/s^2); a sample beyond is refused.
    max_gap: longest interval (s) that is integrated; a longer one is refused: the mechanisation
    coasts over it on its last velocity and restarts its interval at the refused sample's time.
    """

    gyro_range: float = math.radians(2000.0)
    accel_range: float = 16.0 * 9.80665
    max_gap: float = 0.5


@dataclasses.dataclass(frozen=True, slots=True)
class NavState:
    """Navigation solution at time t (s).

    lat, lon: rad; h: ellipsoidal height, m; v_eb_n: (3,) m/s NED; q_nb: (4,) scalar first.
    """

    t: float
    lat: float
    lon: float
    h: float
    v_eb_n: np.ndarray
    q_nb: np.ndarray

    @property
    def C_nb(self):
        return frames.C_from_q(self.q_nb)

    @property
    def rpy(self):
        """(roll, pitch, yaw) rad, ZYX, yaw in [-pi, pi). Shape (3,)."""
        return np.array(frames.rpy_from_q(self.q_nb))


class Strapdown:
    """The NED mechanisation with its state, stepped in place by one IMU sample per call.

    Parameters
    ----------
    nav : NavState
        Initial solution, valid at ``nav.t``.
    increments : bool
        True for increment sensors (:meth:`push_increments`), False for rates (:meth:`push_rates`).
    vertical : VerticalMode
    limits : ImuLimits
    coning_sculling : bool
        Apply the coning and sculling terms to increments (switch off only to measure them).
    aiding_time_constant : float
        Time constant (s) of the ``aided`` vertical loop.
    compiled : bool
        Step with :func:`mechanise_kernel` (numba's), else with :func:`mechanise` in the
        interpreter: the same floats, ~6 us a sample slower, without numba's import and cache
        load (~0.4 s), for a run known to be short (:data:`COMPILED_FROM_SAMPLES`).

    The gyro and accelerometer bias estimates ``gyro_bias_b`` and ``accel_bias_b`` (rad/s, m/s^2,
    body axes) are subtracted from every later sample; the filter sets them through
    :meth:`correct_inplace`. ``counts`` maps each :class:`Reason` to how many samples got it.
    """

    def __init__(self, nav, *, increments=False, vertical=VerticalMode.FREE, limits=ImuLimits(),
                 coning_sculling=True, aiding_time_constant=5.0, compiled=True):
        self.increments = increments
        self.vertical = VerticalMode(vertical)
        self.limits = limits
        self.coning_sculling = coning_sculling
        if aiding_time_constant <= 0.0:
            raise ValueError(f"aiding_time_constant must be > 0 s, got {aiding_time_constant}")
        self._k1 = 2.0 / aiding_time_constant
        self._k2 = 1.0 / aiding_time_constant**2
        self.h_aid = None
        self._vertical_code = _VERTICAL_CODES[self.vertical]
        self._mechanise = mechanise_kernel() if compiled else mechanise
        self.t = float(nav.t)
        q = np.asarray(nav.q_nb, dtype=float)
        # (lat, lon, h, v_n, v_e, v_d, q0, q1, q2, q3) in Python floats: numpy scalars would slow
        # every later step ~2x (a tuple, replaced at each step: a snapshot shares it)
        self._nav = (float(nav.lat), float(nav.lon), float(nav.h), *map(float, nav.v_eb_n),
                     *map(float, q / np.linalg.norm(q)))
        self.gyro_bias_b = (0.0, 0.0, 0.0)
        self.accel_bias_b = (0.0, 0.0, 0.0)
        # previous sample: rates (omega, f) or increments (dtheta, dv); None before the first
        self._prev = None
        self.counts = {reason: 0 for reason in Reason}
        # sums over the covariance interval: T, C_nb dv_b (3), C_nb T (9); see take_interval_means
        # (a tuple, replaced at each step: a snapshot shares it instead of copying it)
        self._acc = _NO_SUMS
        # the limits as floats for the per-sample check
        self._gyro_range, self._accel_range = float(limits.gyro_range), float(limits.accel_range)
        self._max_gap = float(limits.max_gap)

    @property
    def solution(self):
        """(lat, lon, h, v_n, v_e, v_d, q0, q1, q2, q3): rad, m, m/s NED, q_nb scalar first;
        floats (a tuple, the state itself: no copy)."""
        return self._nav

    # the solution's components, read-only
    lat = property(lambda self: self._nav[0])
    lon = property(lambda self: self._nav[1])
    h = property(lambda self: self._nav[2])
    vn = property(lambda self: self._nav[3])
    ve = property(lambda self: self._nav[4])
    vd = property(lambda self: self._nav[5])
    q0 = property(lambda self: self._nav[6])
    q1 = property(lambda self: self._nav[7])
    q2 = property(lambda self: self._nav[8])
    q3 = property(lambda self: self._nav[9])

    # -- public API ---------------------------------------------------------------------------

    def state(self):
        """The current :class:`NavState` (a copy)."""
        nav = self._nav
        return NavState(self.t, nav[0], nav[1], nav[2], np.array(nav[3:6]), np.array(nav[6:10]))

    def push_rates(self, t, gx, gy, gz, ax, ay, az):
        """Integrate to time t (s) with instantaneous omega_ib_b (rad/s) and f_ib_b (m/s^2), in place.

        The first sample at the initial time only seeds the interval; a first sample later than
        the initial time is integrated holding it constant back to the initial time.
        Returns the sample's :class:`Reason` (``accepted`` when integrated or seeded).
        """
        prev = self._prev
        T = t - self.t
        g_max, f_max = self._gyro_range, self._accel_range
        g_min, f_min = -g_max, -f_max
        # a sufficient test for a valid sample (NaN fails every comparison); _check gives the
        # reason of any other
        if not (0.0 < T <= self._max_gap and g_min <= gx <= g_max and g_min <= gy <= g_max
                and g_min <= gz <= g_max and f_min <= ax <= f_max and f_min <= ay <= f_max
                and f_min <= az <= f_max and prev is not None):
            reason = self._check(t, gx, gy, gz, ax, ay, az, 1.0, prev is None)
            if reason is not _ACCEPTED:
                return self._refuse(reason, t, (gx, gy, gz, ax, ay, az))
        self._prev = sample = (gx, gy, gz, ax, ay, az)
        if prev is None:
            if T == 0.0:
                self.counts[_ACCEPTED] += 1
                return _ACCEPTED
            prev = sample
        self._step(t, True, T, prev, sample)
        return _ACCEPTED

    def push_increments(self, t, dthx, dthy, dthz, dvx, dvy, dvz):
        """Integrate to time t (s) with dtheta (rad) and dv (m/s) accumulated over (t_prev, t], in place.

        The first increment covers the initial time to t. Returns the sample's :class:`Reason`.
        """
        T = t - self.t
        reason = self._check(t, dthx, dthy, dthz, dvx, dvy, dvz, T, False)
        if reason is not _ACCEPTED:
            return self._refuse(reason, t, None)
        bgx, bgy, bgz = self.gyro_bias_b
        bax, bay, baz = self.accel_bias_b
        x, y, z = dthx - bgx * T, dthy - bgy * T, dthz - bgz * T
        u, v, w = dvx - bax * T, dvy - bay * T, dvz - baz * T
        prev = self._prev
        self._prev = (x, y, z, u, v, w)
        if not self.coning_sculling:
            self._step(t, False, T, None, self._prev)
            return _ACCEPTED
        # rotation term dtheta x dv / 2 ...
        sx, sy, sz = 0.5 * (y * w - z * v), 0.5 * (z * u - x * w), 0.5 * (x * v - y * u)
        if prev is None:
            self._step(t, False, T, None, (x, y, z, u + sx, v + sy, w + sz))
            return _ACCEPTED
        px, py, pz, pu, pv, pw = prev
        # ... two-sample coning dtheta_prev x dtheta / 12 and sculling
        # (dtheta_prev x dv + dv_prev x dtheta) / 12
        phx = x + (py * z - pz * y) / 12.0
        phy = y + (pz * x - px * z) / 12.0
        phz = z + (px * y - py * x) / 12.0
        sx += (py * w - pz * v + pv * z - pw * y) / 12.0
        sy += (pz * u - px * w + pw * x - pu * z) / 12.0
        sz += (px * v - py * u + pu * y - pv * x) / 12.0
        self._step(t, False, T, None, (phx, phy, phz, u + sx, v + sy, w + sz))
        return _ACCEPTED


    def correct_inplace(self, dr_n, dv_n, psi_n, dgyro_bias_b, daccel_bias_b):
        """Feed estimated errors back into the solution, in place (the filter's closed loop).

        The errors are SINS minus truth: dr_n (3,) m, NED position error; dv_n (3,) m/s; psi_n (3,)
        rad, attitude error with ``C_nb_sins = exp(skew(psi_n)) C_nb_true``; and the bias
        residuals (3,) rad/s and m/s^2 (true minus estimated), which are added to the estimates.
        """
        # the state stays in Python floats: numpy scalars would slow every later step ~2x
        drn, dre, drd = map(float, dr_n)
        dvn, dve, dvd = map(float, dv_n)
        px, py, pz = map(float, psi_n)
        lat, lon, h, vn, ve, vd, q0, q1, q2, q3 = self._nav
        sl = math.sin(lat)
        d = 1.0 - _E2 * sl * sl
        R_E = _A / math.sqrt(d)
        R_N = R_E * (1.0 - _E2) / d
        lat = lat - drn / (R_N + h)
        lon -= dre / ((R_E + h) * math.cos(lat))
        # q_nb <- q(-psi_n) * q_nb
        angle = math.sqrt(px * px + py * py + pz * pz)
        half = 0.5 * angle
        # sin(x)/x by its series where the division would lose digits (error < 1e-17 below 1e-4)
        k = 0.5 - angle * angle / 48.0 if angle < 1e-4 else math.sin(half) / angle
        r0, r1, r2, r3 = math.cos(half), -k * px, -k * py, -k * pz
        p0 = r0 * q0 - r1 * q1 - r2 * q2 - r3 * q3
        p1 = r0 * q1 + r1 * q0 + r2 * q3 - r3 * q2
        p2 = r0 * q2 - r1 * q3 + r2 * q0 + r3 * q1
        p3 = r0 * q3 + r1 * q2 - r2 * q1 + r3 * q0
        n = 1.0 / math.sqrt(p0 * p0 + p1 * p1 + p2 * p2 + p3 * p3)
        self._nav = (lat, lon, h + drd, vn - dvn, ve - dve, vd - dvd, p0 * n, p1 * n, p2 * n, p3 * n)
        bx, by, bz = self.gyro_bias_b
        dx, dy, dz = map(float, dgyro_bias_b)
        self.gyro_bias_b = (bx + dx, by + dy, bz + dz)
        bx, by, bz = self.accel_bias_b
        dx, dy, dz = map(float, daccel_bias_b)
        self.accel_bias_b = (bx + dx, by + dy, bz + dz)

    # h_aid is not state: it is an input, set before each sample by whoever aids (a restore must
    # not bring back an old one; the estimator's replay sets each sample's own)
    _SNAPSHOT_FIELDS = ("t", "_nav", "gyro_bias_b", "accel_bias_b", "_prev", "_acc")

    _get_snapshot_fields = operator.attrgetter(*_SNAPSHOT_FIELDS)

    def snapshot(self):
        """Everything the next steps depend on, for :meth:`restore_inplace`: a tuple of immutable
        values (t first), shared, not copied.

        Taken after every sample for the filter's delayed fusion: one attrgetter call (~0.2 us).
        ``counts`` is not in it: it counts the samples pushed, and a caller that pushes samples
        again after a restore takes them out first (:meth:`uncount`).
        """
        return self._get_snapshot_fields(self)

    def restore_inplace(self, snapshot):
        """Go back to a :meth:`snapshot`, in place (``counts`` stays as it is)."""
        for name, value in zip(self._SNAPSHOT_FIELDS, snapshot, strict=True):
            setattr(self, name, value)

    def uncount(self, reason):
        """Take one sample that got ``reason`` back out of ``counts`` (it will be pushed again)."""
        self.counts[reason] -= 1

    def take_interval_means(self):
        """Interval since the last call: (T s, mean f_ib_n (3,) m/s^2, mean C_nb (3, 3)); resets the sums.

        The filter builds one error-model F from these for the whole covariance interval.
        Returns (0.0, None, None) when nothing was integrated.
        """
        acc = self._acc
        T = acc[0]
        self._acc = _NO_SUMS
        if T == 0.0:
            return 0.0, None, None
        means = np.array(acc[1:]) / T
        return T, means[:3], means[3:].reshape(3, 3)

    # -- the per-sample path ----------------------------------------------------------------

    def _check(self, t, a, b, c, d, e, f, span, seeding):
        """Validate a sample; span is 1 for rates and the interval for increments; a seeding
        (first rate) sample may sit at the initial time."""
        if (t + a + b + c + d + e + f) * 0.0 != 0.0 and not all(
                map(math.isfinite, (t, a, b, c, d, e, f))):
            # NaN or inf somewhere (the sum is the fast test; a finite sum never fails it)
            return Reason.NON_FINITE
        t_last = self.t
        if t <= t_last and (t < t_last or not seeding):
            return Reason.TIME_NOT_INCREASING
        g_max = self._gyro_range * span
        f_max = self._accel_range * span
        if (abs(a) > g_max or abs(b) > g_max or abs(c) > g_max
                or abs(d) > f_max or abs(e) > f_max or abs(f) > f_max):
            return Reason.OUT_OF_RANGE
        if t - t_last > self._max_gap:
            return Reason.IMU_GAP
        return _ACCEPTED

    def _refuse(self, reason, t, sample):
        """Count a refused sample. After a gap, coast over it on the last velocity (attitude and
        velocity held: nothing of the IMU is integrated) and restart the interval at the refused
        sample; the filter grows the covariance over the gap."""
        self.counts[reason] += 1
        if reason is Reason.IMU_GAP:
            T = t - self.t
            lat, lon, h, vn, ve, vd, *q_nb = self._nav
            R_N, R_E = earth.radii(lat)
            lat = float(lat + vn * T / (R_N + h))
            lon = float(lon + ve * T / ((R_E + h) * math.cos(lat)))
            if self.vertical is not VerticalMode.HOLD:
                h -= vd * T
            self._nav = (lat, lon, h, vn, ve, vd, *q_nb)
            self.t = t
            self._prev = sample
        return reason

    def _step(self, t, rates, T, prev, sample):
        """One step to t over T: ``rates``, the previous and this sample (rad/s, m/s^2); else
        sample is (phi rad, dv m/s) in b(k-1). See :func:`mechanise`."""
        aid = self.h_aid
        code = self._vertical_code
        if code == _AIDED_CODE and aid is None:
            code, aid = _FREE_CODE, 0.0
        self._nav, self._acc = self._mechanise(rates, T, prev or sample, sample, self.gyro_bias_b,
                                               self.accel_bias_b, self._nav, code,
                                               0.0 if aid is None else aid, self._k1, self._k2, self._acc)
        self.t = t
        self.counts[_ACCEPTED] += 1


_A, _E2, _OMEGA = earth.A, earth.E2, earth.OMEGA_IE
_G_EQUATOR, _K_SOMIGLIANA = earth.G_EQUATOR, earth._K_SOMIGLIANA
_TWO_OVER_A, _THREE_OVER_A2 = 2.0 / earth.A, 3.0 / earth.A**2
_ONE_F_M, _TWO_F = 1.0 + earth.F_FLATTENING + earth._M, 2.0 * earth.F_FLATTENING
_NO_SUMS = (0.0,) * 13
_ONE_E2 = 1.0 - _E2
_TWO_GN = -8.08e-9 * 2.0  # twice the north gravity coefficient (earth.gravity_n)
_ACCEPTED = Reason.ACCEPTED
# the vertical channel as the kernel takes it (aided without a height: free)
_FREE_CODE, _HOLD_CODE, _AIDED_CODE = 0, 1, 2
_VERTICAL_CODES = {VerticalMode.FREE: _FREE_CODE, VerticalMode.HOLD: _HOLD_CODE,
                   VerticalMode.AIDED: _AIDED_CODE}


def mechanise(rates, T, prev, sample, gyro_bias_b, accel_bias_b, nav, vertical_code, h_aid, k1, k2, sums):
    """One mechanisation step over T (s), in scalar float code: the per-sample kernel of
    :class:`Strapdown`, a pure function (compiled by :func:`mechanise_kernel`).

    rates: sample and prev are this and the previous sample (omega_ib_b rad/s, f_ib_b m/s^2:
    six floats each, the biases gyro_bias_b, accel_bias_b (3,) taken out here), linear over the
    interval; else sample is (phi rad, dv m/s) in b(k-1), coning and sculling applied, and prev
    and the biases are not used. nav: (lat, lon, h, v_n, v_e, v_d, q0, q1, q2, q3) at t_{k-1};
    vertical_code: 0 free, 1 hold, 2 aided on h_aid (m) with the loop gains k1, k2; sums: the
    covariance interval's 13 sums (see :meth:`Strapdown.take_interval_means`).
    Returns (nav at t_k, sums with this step in them).
    """
    if rates:
        gx, gy, gz, ax, ay, az = sample
        p0, p1, p2, p3, p4, p5 = prev
        bgx, bgy, bgz = gyro_bias_b
        bax, bay, baz = accel_bias_b
        # rates over the interval, bias-compensated, as increments of the linear model
        w0x, w0y, w0z = (p0 - bgx) * T, (p1 - bgy) * T, (p2 - bgz) * T
        w1x, w1y, w1z = (gx - bgx) * T, (gy - bgy) * T, (gz - bgz) * T
        u0x, u0y, u0z = (p3 - bax) * T, (p4 - bay) * T, (p5 - baz) * T
        u1x, u1y, u1z = (ax - bax) * T, (ay - bay) * T, (az - baz) * T
        phx = 0.5 * (w0x + w1x) + (w0y * w1z - w0z * w1y) / 12.0
        phy = 0.5 * (w0y + w1y) + (w0z * w1x - w0x * w1z) / 12.0
        phz = 0.5 * (w0z + w1z) + (w0x * w1y - w0y * w1x) / 12.0
        dwx, dwy, dwz = w1x - w0x, w1y - w0y, w1z - w0z
        dux, duy, duz = u1x - u0x, u1y - u0y, u1z - u0z
        # integral of alpha(tau) x f(tau): w0 x u0 / 2 + w0 x du / 3 + dw x u0 / 6 + dw x du / 8
        # = w0 x (u0 / 2 + du / 3) + dw x (u0 / 6 + du / 8)
        ax_, ay_, az_ = 0.5 * u0x + dux / 3.0, 0.5 * u0y + duy / 3.0, 0.5 * u0z + duz / 3.0
        bx_, by_, bz_ = u0x / 6.0 + dux / 8.0, u0y / 6.0 + duy / 8.0, u0z / 6.0 + duz / 8.0
        dvx = 0.5 * (u0x + u1x) + (w0y * az_ - w0z * ay_ + dwy * bz_ - dwz * by_)
        dvy = 0.5 * (u0y + u1y) + (w0z * ax_ - w0x * az_ + dwz * bx_ - dwx * bz_)
        dvz = 0.5 * (u0z + u1z) + (w0x * ay_ - w0y * ax_ + dwx * by_ - dwy * bx_)
    else:
        phx, phy, phz, dvx, dvy, dvz = sample
    # body rotation within the interval, third order: phi x (phi x dv) / 6 (Groves eq. 5.72)
    cx, cy, cz = phy * dvz - phz * dvy, phz * dvx - phx * dvz, phx * dvy - phy * dvx
    dvx += (phy * cz - phz * cy) / 6.0
    dvy += (phz * cx - phx * cz) / 6.0
    dvz += (phx * cy - phy * cx) / 6.0
    lat, lon, h, vn, ve, vd, q0, q1, q2, q3 = nav
    sl, cl = math.sin(lat), math.cos(lat)
    s2 = sl * sl
    d = 1.0 - _E2 * s2
    root = math.sqrt(d)
    R_E = _A / root
    R_N = R_E * _ONE_E2 / d
    inv_n, inv_e = 1.0 / (R_N + h), 1.0 / (R_E + h)
    tl = sl / cl
    # omega_in_n = omega_ie_n + omega_en_n (Groves eqs. 2.123, 5.44)
    ie_n, ie_d = _OMEGA * cl, -_OMEGA * sl
    en_n, en_d = ve * inv_e, ve * tl * inv_e
    win_n = ie_n + en_n
    win_e = -vn * inv_n
    win_d = ie_d - en_d
    # C_nb at t_{k-1}
    a0, a1, a2, a3 = q0 * q0, q1 * q1, q2 * q2, q3 * q3
    c00 = a0 + a1 - a2 - a3
    c11 = a0 - a1 + a2 - a3
    c22 = a0 - a1 - a2 + a3
    b12, b03, b13, b02, b23, b01 = q1 * q2, q0 * q3, q1 * q3, q0 * q2, q2 * q3, q0 * q1
    c01, c10 = 2.0 * (b12 - b03), 2.0 * (b12 + b03)
    c02, c20 = 2.0 * (b13 + b02), 2.0 * (b13 - b02)
    c12, c21 = 2.0 * (b23 - b01), 2.0 * (b23 + b01)
    fn = c00 * dvx + c01 * dvy + c02 * dvz
    fe = c10 * dvx + c11 * dvy + c12 * dvz
    fd = c20 * dvx + c21 * dvy + c22 * dvz
    hT = 0.5 * T
    # the n frame turns by omega_in_n T over the interval
    dvn = fn - hT * (win_e * fd - win_d * fe)
    dve = fe - hT * (win_d * fn - win_n * fd)
    dvd = fd - hT * (win_n * fe - win_e * fn)
    # normal gravity (same formula as earth.gravity_n, inlined)
    g0 = _G_EQUATOR * (1.0 + _K_SOMIGLIANA * s2) / root
    g_d = g0 * (1.0 - _TWO_OVER_A * (_ONE_F_M - _TWO_F * s2) * h + _THREE_OVER_A2 * h * h)
    g_n = _TWO_GN * h * sl * cl
    # Coriolis and transport: (2 omega_ie + omega_en) x v at the predicted mid-interval velocity
    cn = 2.0 * ie_n + en_n
    ce = win_e
    cd = 2.0 * ie_d - en_d
    mn = vn + 0.5 * (dvn + g_n * T)
    me = ve + 0.5 * dve
    md = vd + 0.5 * (dvd + g_d * T)
    vn1 = vn + dvn + (g_n - (ce * md - cd * me)) * T
    ve1 = ve + dve - (cd * mn - cn * md) * T
    vd1 = vd + dvd + (g_d - (cn * me - ce * mn)) * T
    # attitude: q_nb <- q(-omega_in_n T) * q_nb * q(phi)
    a2 = phx * phx + phy * phy + phz * phz
    if a2 < 1e-12:
        # series of cos(a/2) and sin(a/2)/a: truncation error below 1e-26
        r0, k = 1.0 - a2 / 8.0, 0.5 - a2 / 48.0
    else:
        a = math.sqrt(a2)
        half = 0.5 * a
        r0, k = math.cos(half), math.sin(half) / a
    r1, r2, r3 = k * phx, k * phy, k * phz
    p0 = q0 * r0 - q1 * r1 - q2 * r2 - q3 * r3
    p1 = q0 * r1 + q1 * r0 + q2 * r3 - q3 * r2
    p2 = q0 * r2 - q1 * r3 + q2 * r0 + q3 * r1
    p3 = q0 * r3 + q1 * r2 - q2 * r1 + q3 * r0
    # |omega_in T| < 1e-5 rad: second-order quaternion, error below 1e-20
    m_hT = -hT
    n1, n2, n3 = m_hT * win_n, m_hT * win_e, m_hT * win_d
    n0 = 1.0 - 0.5 * (n1 * n1 + n2 * n2 + n3 * n3)
    q0 = n0 * p0 - n1 * p1 - n2 * p2 - n3 * p3
    q1 = n0 * p1 + n1 * p0 + n2 * p3 - n3 * p2
    q2 = n0 * p2 - n1 * p3 + n2 * p0 + n3 * p1
    q3 = n0 * p3 + n1 * p2 - n2 * p1 + n3 * p0
    s = 1.0 / math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
    # vertical channel
    if vertical_code == _HOLD_CODE:
        vd1, h1 = vd, h
    else:
        h1 = h - hT * (vd + vd1)
        if vertical_code == _AIDED_CODE:
            err = h1 - h_aid
            h1 -= k1 * err * T
            vd1 += k2 * err * T
    # position, trapezoidal (Groves eq. 5.56)
    lat1 = lat + hT * (vn * inv_n + vn1 / (R_N + h1))
    sl1 = math.sin(lat1)
    cl1 = math.cos(lat1)
    s21 = sl1 * sl1
    root1 = math.sqrt(1.0 - _E2 * s21)
    lon += hT * (ve * inv_e / cl + ve1 / ((_A / root1 + h1) * cl1))
    u0, u1, u2, u3, u4, u5, u6, u7, u8, u9, u10, u11, u12 = sums
    return ((lat1, lon, h1, vn1, ve1, vd1, q0 * s, q1 * s, q2 * s, q3 * s),
            (u0 + T, u1 + fn, u2 + fe, u3 + fd, u4 + c00 * T, u5 + c01 * T, u6 + c02 * T,
             u7 + c10 * T, u8 + c11 * T, u9 + c12 * T, u10 + c20 * T, u11 + c21 * T, u12 + c22 * T))


# a run of fewer samples is faster in the interpreter: numba's import and cache load (~0.4 s)
# repay themselves at ~6 us a sample from ~70 000 samples (6 min at 200 Hz)
COMPILED_FROM_SAMPLES = 100_000


def _mechanise_signature(numba):
    f64, tup = numba.float64, numba.types.UniTuple
    return numba.types.Tuple((tup(f64, 10), tup(f64, 13)))(
        numba.boolean, f64, tup(f64, 6), tup(f64, 6), tup(f64, 3), tup(f64, 3), tup(f64, 10), numba.int64,
        f64, f64, f64, tup(f64, 13))


@functools.cache
def mechanise_kernel():
    """:func:`mechanise` compiled (:mod:`companion.kernels`): ~0.5 us a step, where the
    interpreter takes ~7 us."""
    return kernels.compiled(mechanise, _mechanise_signature)


# -- the vectorised reference -----------------------------------------------------------------

def coning_sculling(dtheta, dv):
    """Two-sample coning and sculling over a stack of increments (the reference for increments).

    dtheta: (n, 3) rad, dv: (n, 3) m/s, row k over (t_{k-1}, t_k]; row 0 has no predecessor.
    Returns (phi, dv_b): (n, 3) rotation vectors and (n, 3) velocity increments in b(k-1).
    """
    dtheta = np.asarray(dtheta, dtype=float)
    dv = np.asarray(dv, dtype=float)
    dtheta_prev = np.vstack([np.zeros(3), dtheta[:-1]])
    dv_prev = np.vstack([np.zeros(3), dv[:-1]])
    phi = dtheta + np.cross(dtheta_prev, dtheta) / 12.0
    dv_b = (dv + 0.5 * np.cross(dtheta, dv)
            + (np.cross(dtheta_prev, dv) + np.cross(dv_prev, dtheta)) / 12.0)
    return phi, dv_b


def increments_from_rates(omega0, omega1, f0, f1, T):
    """Rotation vector and velocity increment in b(k-1) for rates linear over the interval T (s).

    omega0, omega1: (3,) rad/s at t_{k-1}, t_k; f0, f1: (3,) m/s^2. Returns (phi (3,), dv_b (3,)).
    """
    w0, dw = omega0 * T, (omega1 - omega0) * T
    u0, du = f0 * T, (f1 - f0) * T
    phi = w0 + 0.5 * dw + np.cross(w0, w0 + dw) / 12.0
    # integral over the interval of alpha(tau) x f(tau), alpha = w0 tau/T + dw (tau/T)^2 / 2
    scull = (np.cross(w0, u0) / 2.0 + np.cross(w0, du) / 3.0 + np.cross(dw, u0) / 6.0
             + np.cross(dw, du) / 8.0)
    return phi, u0 + 0.5 * du + scull


def nav_step_reference(nav, phi, dv_b, t, *, vertical=VerticalMode.FREE, h_aid=None,
                       aiding_time_constant=5.0):
    """One mechanisation step from ``nav`` (NavState at t_{k-1}) to t, written with numpy.

    phi: (3,) rad and dv_b: (3,) m/s, in b(k-1) (from :func:`coning_sculling` or
    :func:`increments_from_rates`). Returns the NavState at t. Same algorithm as
    :func:`mechanise`, for parity tests.
    """
    T = t - nav.t
    v0 = nav.v_eb_n
    omega_ie = earth.omega_ie_n(nav.lat)
    omega_en = earth.omega_en_n(nav.lat, nav.h, v0)
    omega_in = omega_ie + omega_en
    dv_n = nav.C_nb @ (dv_b + np.cross(phi, np.cross(phi, dv_b)) / 6.0)
    dv_n = dv_n - 0.5 * T * np.cross(omega_in, dv_n)
    g = earth.gravity_n(nav.lat, nav.h)
    v_mid = v0 + 0.5 * (dv_n + g * T)
    v1 = v0 + dv_n + (g - np.cross(2.0 * omega_ie + omega_en, v_mid)) * T
    q = frames.q_multiply(frames.q_from_rotvec(-omega_in * T),
                          frames.q_multiply(nav.q_nb, frames.q_from_rotvec(phi)))
    q = q / np.linalg.norm(q)
    if vertical is VerticalMode.HOLD:
        v1[2], h1 = v0[2], nav.h
    else:
        h1 = nav.h - 0.5 * T * (v0[2] + v1[2])
        if vertical is VerticalMode.AIDED and h_aid is not None:
            err = h1 - h_aid
            h1 -= 2.0 / aiding_time_constant * err * T
            v1[2] += err * T / aiding_time_constant**2
    R_N0, R_E0 = earth.radii(nav.lat)
    lat1 = nav.lat + 0.5 * T * (v0[0] / (R_N0 + nav.h) + v1[0] / (R_N0 + h1))
    _, R_E1 = earth.radii(lat1)
    lon1 = nav.lon + 0.5 * T * (v0[1] / ((R_E0 + nav.h) * np.cos(nav.lat))
                                + v1[1] / ((R_E1 + h1) * np.cos(lat1)))
    return NavState(t, lat1, lon1, h1, v1, q)
